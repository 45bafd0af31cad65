"""The host's heartbeat sent without Python's interpreter lock, where the line is a file descriptor.

A Python thread that sends the heartbeat needs the interpreter's lock for each beat; a thread of ours
holding it and preempted by another real-time process silences every beat meanwhile (340 ms seen, past
the devices' 0.25 s watchdog: docs/RELIABILITY.md). Here the beat is a loop in machine code, compiled
from the LLVM IR below by llvmlite (numba's code generator, without numba: about 0.04 s to import and
compile, where numba's import alone is 0.2-0.4 s) the first time, and kept as a shared library that later
processes load in a millisecond (``__pycache__/aot``, named by the IR); it is called through ctypes,
which lets go of the lock for the call. It sleeps to absolute deadlines (``clock_nanosleep``, TIMER_ABSTIME) and sends
each beat with one ``write()`` of a frame encoded beforehand: every counter value (0-255) for every
host state, as the line carries it (the serial envelope, COBS with a CRC, or slcan's ASCII).

One ``write()`` of a frame is atomic against the host's other writes on the same tty: the kernel
holds the tty's ``atomic_write_lock`` for the whole of each write(2). A write the tty takes in part
(a non-blocking line whose far end stopped reading) is counted as a failure; the frame's rest is not
written, and the receiver's deframer drops the piece at the next delimiter.

What stops the beat, as a Python beat would stop: the process stopped or frozen (the loop is one of
its threads), the heartbeat released (a flag the loop reads at least every 5 ms: it sleeps to each
beat's deadline in slices, so that a release at a run's end does not wait up to a period for it), and
the Python side gone quiet for :data:`PYTHON_SILENT_S`: a host whose interpreter is hung, not merely
late, is a host gone quiet, and its devices must stop. A Python thread of the link (:meth:`NativeBeat.serve`'s) keeps that
deadline fed, passes the host state, and hands each beat sent to the link's taps (the log records
the heartbeats, with the time they were written).

Where there is no descriptor (python-can's in-process virtual bus, an adapter's own API), or no
llvmlite, or a platform other than Linux, :func:`native_beat` returns None and the link's Python
thread beats as before.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import hashlib
import importlib.util
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from .stalls import CLOCK

PYTHON_SILENT_S = 2.0  # the interpreter quiet this long (hung, not late: 0.34 s is the longest seen) stops the beat
RING = 4096  # beats remembered for the taps between two tends: 200 s at 20 Hz

# ctl: the words the loop and Python share (int64 each)
STOP, STATE, ALIVE_UNTIL_NS, BEATS, SENT, FAILED, LAST_ERRNO, PERIOD_NS, FD, STRIDE = range(10)
WRITE, NANOSLEEP, GETTIME, ERRNO_AT, RING_SIZE, STATES = range(10, 16)
CTL_WORDS = 16

# i64 beat(ptr ctl, ptr frames, ptr lens, ptr ring): beats until ctl[STOP]; returns the beats made.
# Linux's numbers: CLOCK_REALTIME 0, CLOCK_MONOTONIC 1, TIMER_ABSTIME 1, EINTR 4; a timespec is two i64.
_IR = r"""
define i64 @beat(ptr %ctl, ptr %frames, ptr %lens, ptr %ring) {
entry:
  %ts = alloca { i64, i64 }, align 8
  %ts_sec = getelementptr { i64, i64 }, ptr %ts, i32 0, i32 0
  %ts_nsec = getelementptr { i64, i64 }, ptr %ts, i32 0, i32 1
  %p_write = getelementptr i64, ptr %ctl, i64 10
  %write_i = load i64, ptr %p_write
  %write = inttoptr i64 %write_i to ptr
  %p_sleep = getelementptr i64, ptr %ctl, i64 11
  %sleep_i = load i64, ptr %p_sleep
  %sleep = inttoptr i64 %sleep_i to ptr
  %p_gettime = getelementptr i64, ptr %ctl, i64 12
  %gettime_i = load i64, ptr %p_gettime
  %gettime = inttoptr i64 %gettime_i to ptr
  %p_errno = getelementptr i64, ptr %ctl, i64 13
  %errno_i = load i64, ptr %p_errno
  %errno_at = inttoptr i64 %errno_i to ptr
  %p_period = getelementptr i64, ptr %ctl, i64 7
  %period = load i64, ptr %p_period
  %p_fd = getelementptr i64, ptr %ctl, i64 8
  %fd64 = load i64, ptr %p_fd
  %fd = trunc i64 %fd64 to i32
  %p_stride = getelementptr i64, ptr %ctl, i64 9
  %stride = load i64, ptr %p_stride
  %p_ringn = getelementptr i64, ptr %ctl, i64 14
  %ringn = load i64, ptr %p_ringn
  %p_stop = getelementptr i64, ptr %ctl, i64 0
  %p_state = getelementptr i64, ptr %ctl, i64 1
  %p_alive = getelementptr i64, ptr %ctl, i64 2
  %p_beats = getelementptr i64, ptr %ctl, i64 3
  %p_sent = getelementptr i64, ptr %ctl, i64 4
  %p_failed = getelementptr i64, ptr %ctl, i64 5
  %p_lasterr = getelementptr i64, ptr %ctl, i64 6
  %r0 = call i32 %gettime(i32 1, ptr %ts)
  %start = call i64 @ns(ptr %ts)
  br label %next

next:                                   ; the next deadline, one period on
  %due_prev = phi i64 [ %start, %entry ], [ %due_kept, %after ]
  %due = add i64 %due_prev, %period
  br label %slice

slice:                                  ; to the deadline in slices of at most 5 ms: a stop is seen within one
  %r4 = call i32 %gettime(i32 1, ptr %ts)
  %now0 = call i64 @ns(ptr %ts)
  %slice_end = add i64 %now0, 5000000
  %short = icmp slt i64 %due, %slice_end
  %until = select i1 %short, i64 %due, i64 %slice_end
  %sec = sdiv i64 %until, 1000000000
  %nsec = srem i64 %until, 1000000000
  store i64 %sec, ptr %ts_sec
  store i64 %nsec, ptr %ts_nsec
  br label %sleep_again

sleep_again:                            ; to the slice's absolute end; a signal's EINTR sleeps again
  %rs = call i32 %sleep(i32 1, i32 1, ptr %ts, ptr null)
  %intr = icmp eq i32 %rs, 4
  br i1 %intr, label %sleep_again, label %woke

woke:
  %stop = load atomic i64, ptr %p_stop acquire, align 8
  %stopping = icmp ne i64 %stop, 0
  br i1 %stopping, label %done, label %due_yet

due_yet:                                ; the slice ended at the deadline: beat; else sleep on
  %reached = icmp eq i64 %until, %due
  br i1 %reached, label %check, label %slice

check:                                  ; Python quiet too long: the host is hung, send nothing
  %r1 = call i32 %gettime(i32 1, ptr %ts)
  %now = call i64 @ns(ptr %ts)
  %alive = load atomic i64, ptr %p_alive acquire, align 8
  %hung = icmp sgt i64 %now, %alive
  br i1 %hung, label %after, label %send

send:
  %k = load i64, ptr %p_beats
  %state = load atomic i64, ptr %p_state acquire, align 8
  %counter = and i64 %k, 255
  %row = mul i64 %state, 256
  %slot = add i64 %row, %counter
  %p_len = getelementptr i64, ptr %lens, i64 %slot
  %len = load i64, ptr %p_len
  %offset = mul i64 %slot, %stride
  %frame = getelementptr i8, ptr %frames, i64 %offset
  %n = call i64 %write(i32 %fd, ptr %frame, i64 %len)
  %k1 = add i64 %k, 1
  store i64 %k1, ptr %p_beats
  %whole = icmp eq i64 %n, %len
  br i1 %whole, label %sent, label %failed

sent:                                   ; the ring entry first, then the count that publishes it
  %r2 = call i32 %gettime(i32 0, ptr %ts)
  %wall = call i64 @ns(ptr %ts)
  %s = load i64, ptr %p_sent
  %at = urem i64 %s, %ringn
  %at2 = mul i64 %at, 2
  %p_t = getelementptr i64, ptr %ring, i64 %at2
  store i64 %wall, ptr %p_t
  %at3 = add i64 %at2, 1
  %p_slot = getelementptr i64, ptr %ring, i64 %at3
  store i64 %slot, ptr %p_slot
  %s1 = add i64 %s, 1
  store atomic i64 %s1, ptr %p_sent release, align 8
  br label %after

failed:
  %e = call ptr %errno_at()
  %ev = load i32, ptr %e
  %ev64 = sext i32 %ev to i64
  store i64 %ev64, ptr %p_lasterr
  %f = load i64, ptr %p_failed
  %f1 = add i64 %f, 1
  store atomic i64 %f1, ptr %p_failed release, align 8
  br label %after

after:                                  ; woken more than a period late (a stall): realign, no burst
  %r3 = call i32 %gettime(i32 1, ptr %ts)
  %late_now = call i64 @ns(ptr %ts)
  %lag = sub i64 %late_now, %due
  %behind = icmp sgt i64 %lag, %period
  %due_kept = select i1 %behind, i64 %late_now, i64 %due
  br label %next

done:
  %made = load i64, ptr %p_beats
  ret i64 %made
}

define internal i64 @ns(ptr %ts) {
  %p_sec = getelementptr { i64, i64 }, ptr %ts, i32 0, i32 0
  %p_nsec = getelementptr { i64, i64 }, ptr %ts, i32 0, i32 1
  %sec = load i64, ptr %p_sec
  %nsec = load i64, ptr %p_nsec
  %s_ns = mul i64 %sec, 1000000000
  %t = add i64 %s_ns, %nsec
  ret i64 %t
}
"""

_LOOP = None  # (engine or library, function) once loaded: one per process
_LOOP_LOCK = threading.Lock()
_BEAT_TYPE = ctypes.CFUNCTYPE(ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p)


def _library_path() -> Path:
    """Where the loop is kept compiled between processes: named by its IR, so an edit is a new file."""
    key = hashlib.sha256(f"{_IR}|{sys.platform}|{os.uname().machine}".encode()).hexdigest()[:16]
    return Path(__file__).resolve().parent / "__pycache__" / "aot" / f"heartbeat-{key}.so"


def _loop():
    """The beat loop, a ctypes function that releases the lock: from the shared library a first process
    compiled (loaded in about a millisecond), else compiled now by llvmlite's MCJIT (about 0.04 s) and kept
    as that library for the next (an object file linked by the C compiler; without one, every process
    compiles it)."""
    global _LOOP
    with _LOOP_LOCK:
        if _LOOP is None:
            path = _library_path()
            try:
                library = ctypes.CDLL(str(path))
                _LOOP = (library, _BEAT_TYPE(("beat", library)))
            except OSError:  # not built yet (or damaged: built again below)
                _LOOP = _compiled(path)
        return _LOOP[1]


def _compiled(path: Path):
    import llvmlite.binding as llvm

    llvm.initialize_native_target()
    llvm.initialize_native_asmprinter()
    module = llvm.parse_assembly(_IR)
    module.verify()
    target = llvm.Target.from_default_triple()
    engine = llvm.create_mcjit_compiler(module, target.create_target_machine(opt=2))
    engine.finalize_object()
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        _keep(target.create_target_machine(opt=2, reloc="pic", codemodel="default").emit_object(module), path)
    return engine, _BEAT_TYPE(engine.get_function_address("beat"))


def _keep(obj: bytes, path: Path) -> None:
    """The loop's object code linked into ``path`` (atomically: a reader sees the whole library or none)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=".heartbeat-") as tmp:
        Path(tmp, "beat.o").write_bytes(obj)
        subprocess.run([os.environ.get("CC", "cc"), "-shared", "-o", "beat.so", "beat.o"], cwd=tmp, check=True,
                       stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=30)
        os.replace(Path(tmp, "beat.so"), path)
    for old in path.parent.glob("heartbeat-*.so"):  # an earlier IR's
        if old != path:
            with contextlib.suppress(OSError):
                old.unlink()


def prepare() -> None:
    """Load the beat loop now (compiled by the first process, about 0.04 s, then a library to load): ``bench run``
    does it while it waits for the devices' process, so that the links' heartbeats start at once under START."""
    _loop()


def _libc_addresses() -> tuple[int, int, int, int]:
    libc = ctypes.CDLL(None, use_errno=True)
    return tuple(ctypes.cast(getattr(libc, name), ctypes.c_void_p).value
                 for name in ("write", "clock_nanosleep", "clock_gettime", "__errno_location"))


def line_of(transport) -> tuple[int, object] | None:
    """(the descriptor, frame encoder ``(id, data) -> bytes``) of a transport whose line is a file
    descriptor that one write() puts a frame on: the serial envelope (pyserial or our pty), or
    python-can's slcan over a serial line. None for any other (python-can's virtual bus, socketcan...)."""
    serial_transport = sys.modules.get("drivers.serial_transport")  # not imported: not a serial transport
    if serial_transport is not None and isinstance(transport, serial_transport.SerialTransport):
        from .framing import encode_frame

        fd = _fd(transport.port)
        return None if fd is None else (fd, encode_frame)
    bus = getattr(transport, "bus", None)
    port = getattr(bus, "serialPortOrig", None)  # python-can's slcanBus
    if port is None or getattr(transport, "fd", True):  # CAN FD frames: python-can's other letters; not here
        return None
    fd = _fd(port)
    return None if fd is None else (fd, _slcan)


def _fd(port) -> int | None:
    for get in (lambda: port.master_fd, lambda: port.fileno()):  # our PtyPort; pyserial's Serial
        try:
            fd = get()
        except (AttributeError, OSError, ValueError, TypeError, NotImplementedError):
            continue
        if isinstance(fd, int) and fd >= 0:
            return fd
    return None


def _slcan(arbitration_id: int, data: bytes) -> bytes:
    """A standard-ID data frame as python-can's slcanBus.send writes it (``t`` id dlc data, CR)."""
    return f"t{arbitration_id:03X}{len(data):d}{data.hex().upper()}\r".encode()


class NativeBeat:
    """One link's heartbeat in the compiled loop: :meth:`serve` on the thread that beats (the loop, tended
    by a Python thread, until told to stop); :meth:`run`, :meth:`feed`, :meth:`sent` its parts."""

    def __init__(self, fd: int, frame_id: int, encode_data, encode_frame, states: int, period_s: float):
        self.data = [encode_data(k & 0xFF, k >> 8) for k in range(states * 256)]  # slot = state * 256 + counter
        frames = [encode_frame(frame_id, d) for d in self.data]
        stride = max(len(f) for f in frames)
        # ctypes' own arrays (numpy would be 0.2 s of import for a link that has none yet)
        self.frames = ctypes.create_string_buffer(b"".join(f.ljust(stride, b"\0") for f in frames))
        self.lens = (ctypes.c_int64 * len(frames))(*map(len, frames))
        self.ring = (ctypes.c_int64 * (2 * RING))()
        self.ctl = (ctypes.c_int64 * CTL_WORDS)()
        self.fd = os.dup(fd)  # ours: the transport's number closed and reused can never take a beat
        c = self.ctl
        c[WRITE], c[NANOSLEEP], c[GETTIME], c[ERRNO_AT] = _libc_addresses()
        c[PERIOD_NS], c[FD], c[STRIDE], c[RING_SIZE], c[STATES] = int(period_s * 1e9), self.fd, stride, RING, states
        self.states = states
        self.taken = 0  # beats handed to the taps
        self.failures_seen = 0
        self.skipped = 0  # beats not written because the line was full for the moment (EAGAIN)
        self._loop = _loop()
        self.feed()

    def feed(self, host_state: int = 0) -> None:
        """The Python side is alive: beats may go on for PYTHON_SILENT_S more; the host state to send."""
        self.ctl[STATE] = min(max(int(host_state), 0), self.states - 1)
        self.ctl[ALIVE_UNTIL_NS] = time.monotonic_ns() + int(PYTHON_SILENT_S * 1e9)

    def run(self) -> int:
        """Beat until :meth:`stop` (without the interpreter's lock); the beats made."""
        return int(self._loop(*map(ctypes.addressof, (self.ctl, self.frames, self.lens, self.ring))))

    def stop(self) -> None:
        self.ctl[STOP] = 1

    def close(self) -> None:
        """After :meth:`run` returned: the descriptor given back."""
        os.close(self.fd)

    def serve(self, stop: threading.Event, host_state, on_sent, on_failure) -> None:
        """Beat on this thread (without the lock) until ``stop`` is set, tended by a Python thread every
        period: fed, given ``host_state()``, each beat written handed to ``on_sent(time_ns, data)``, a new
        failure to ``on_failure(why)``. Returns once the loop has ended and the last beats are handed on."""
        period_s = self.ctl[PERIOD_NS] / 1e9

        def tend() -> None:
            while True:
                deadline = CLOCK.deadline(period_s)
                stopping = stop.wait(period_s)
                CLOCK.woke(deadline)  # woken late: the process did not run (drivers.stalls)
                if stopping:
                    self.stop()
                    return
                self.feed(host_state())
                self._hand_on(on_sent, on_failure)

        self.feed(host_state())
        tender = threading.Thread(target=tend, name=f"{threading.current_thread().name} tender", daemon=True)
        tender.start()
        try:
            self.run()
        finally:
            self.stop()
            tender.join()
            self.close()
        self._hand_on(on_sent, on_failure)

    def _hand_on(self, on_sent, on_failure) -> None:
        for t_ns, data in self.sent():
            on_sent(t_ns, data)
        why = self.new_failure()
        if why is not None:
            on_failure(why)

    def sent(self) -> list[tuple[int, bytes]]:
        """(wall time ns, data) of each beat written since the last call, oldest first."""
        upto = self.ctl[SENT]
        first = max(self.taken, upto - RING)
        out = []
        for i in range(first, upto):
            at = 2 * (i % RING)
            out.append((self.ring[at], self.data[self.ring[at + 1]]))
        self.taken = upto
        return out

    def new_failure(self) -> str | None:
        """Why the latest beat was not written, if beats failed since the last call. A line that is full for the
        moment (EAGAIN: the far end has not read yet) is not a failure: its beats are skipped and counted in
        :attr:`skipped` (a Python beat would have waited for room; a far end that reads no more trips its own
        watchdog, which the host sees)."""
        failed = self.ctl[FAILED]
        if failed == self.failures_seen:
            return None
        new, self.failures_seen = failed - self.failures_seen, failed
        if self.ctl[LAST_ERRNO] in (errno.EAGAIN, errno.EWOULDBLOCK):
            self.skipped += new
            return None
        return os.strerror(self.ctl[LAST_ERRNO])


def native_beat(transport, codec, states: int, period_s: float) -> NativeBeat | None:
    """The compiled heartbeat for ``transport``'s line, or None where it cannot be (see the module's docstring)."""
    if not sys.platform.startswith("linux"):
        return None
    line = line_of(transport)
    if line is None:
        return None
    if _LOOP is None and importlib.util.find_spec("llvmlite") is None:  # numba's dependency; absent, Python beats
        return None
    fd, encode_frame = line
    try:
        return NativeBeat(fd, codec.frame_id, lambda counter, state: codec.encode((counter, state)), encode_frame,
                          states, period_s)
    except (RuntimeError, OSError, ImportError):  # no executable memory (SELinux), LLVM refusing: the Python thread beats, and the
        return None  # link's heartbeat_scheduling (in the log's identity metadata) does not say "without the lock"
