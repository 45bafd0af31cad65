"""The MCAP recorder: everything about one run in one file, written off the acquisition path.

Producers (link taps, sample listeners, the runner) only append to a queue. A sender thread hands
the queue over in batches, every ``BATCH_S``, to a child process that turns the items into
protobuf messages and MCAP records (bench/mcapwriter.py): the serialising runs on the other core,
not under the acquisition's GIL. The child answers each batch once it is written, and the sender
hands over the next only then: at most one batch is in the child's hands and not yet on disk.
Each item is also appended, as it is queued, to the run's journal beside the log (bench/journal.py),
so that batches and chunks can be large (half the CPU of small ones) and a kill still loses nothing the
recorder was given: a bench killed with its writer leaves a log cut at a chunk, which ``bench recover``
completes from the journal; a bench killed alone leaves the child to write the journal's tail and
finish the file. A log closed whole takes its journal with it.

Topics: ``/frames`` (every raw frame, both directions, batched per bus per writer cycle: a
``RawFrames`` message holds parallel arrays), ``/ema/telemetry``, ``/load_sim/telemetry``
(one message per sample), ``/commands`` (the host's frames to the devices, decoded), ``/events``
(state transitions, faults, the end cause), ``/metrics``. Log time: host clock, ns; publish time
of telemetry: device time since START, ns.
"""

from __future__ import annotations

import collections
import os
import pickle
import signal
import socket
import tempfile
import threading
import time
from pathlib import Path

from drivers.link import Link
from drivers.telemetry import EmaSample

from . import batch, journal, mcapwriter, start_method
from .errors import BenchError
from .listener import Event, Listener, RunEnd, RunStart
from .signals import STOP_SIGNALS

BATCH_S = 0.02  # wall time between batches at most
BATCH_DEVICE_S = 0.4  # device time in one batch at most: as fast as possible, batches come more often
MIN_BATCH_S = 0.002
T_S = EmaSample._fields.index("t_s")
PIPE_BYTES = 16 * 1024  # the kernel doubles it; a batch waits for the last one's answer in any case
BACKLOG_SAMPLES = 400  # per telemetry queue; beyond it the producer waits for the sender
BACKLOG_WAIT_S = 1.0  # and at most this long: a stuck writer is the sender's to report, not a reason to hang
SYNC_TIMEOUT_S = 30.0
OUTSTANDING = 1  # batches handed to the writer and not yet answered, at most (2: +13 % loaded, but kill -9 lost up to 0.43 s)


class Recorder(Listener):
    """A listener (bench/listener.py) that logs the stream, and the log's own writer of metadata,
    attachments and raw frames."""

    def __init__(self, path: str | Path, *, library: str = "ema-bench", quota_bytes: int | None = None,
                 full_at_s: float | None = None):
        """``quota_bytes``, ``full_at_s``: the log's disk fills after that many bytes, or at that device
        time, and writes fail as on a full disk (fault injection)."""
        self.path = Path(path)
        try:  # a scratch file tried beside it, not the log's own name: a refused run leaves no empty log
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, scratch = tempfile.mkstemp(prefix=f".{self.path.name}.", dir=self.path.parent)
            os.close(fd)
            os.unlink(scratch)
        except OSError as err:
            raise BenchError(f"cannot write the run log '{self.path}': {err.strerror or err}; check run.output_dir") from err
        self.error: str | None = None  # why the log could not be written, once it could not
        self.on_failure = None  # called once, from any thread, with the reason in one line
        ctx = start_method.context()  # fork when it is safe, at once; else spawn (bench/start_method.py)
        self.start_method = ctx.get_start_method()
        self._conn, child_conn = ctx.Pipe()
        for end, option in ((self._conn, socket.SO_SNDBUF), (child_conn, socket.SO_RCVBUF)):
            # a small pipe: batches wait in the queues, whose bound holds the devices back (see _bounded)
            with socket.socket(fileno=os.dup(end.fileno())) as sock:
                sock.setsockopt(socket.SOL_SOCKET, option, PIPE_BYTES)
        try:  # every item on disk as it is queued: what a kill finds in the queues and the writer is not lost
            self._journal: journal.Journal | None = journal.Journal(journal.beside(self.path))
        except OSError as err:
            raise BenchError(f"the run log '{self.path}' could not be written: its journal "
                             f"'{journal.beside(self.path)}': {mcapwriter.write_error(err)}; nothing moved") from err
        self.journal_error: str | None = None
        self._process = ctx.Process(target=mcapwriter.serve, name="ema-bench recorder", daemon=True,
                                    args=(str(self.path), library, child_conn, self._conn, quota_bytes, full_at_s,
                                          str(self._journal.directory)))
        # The writer ignores the stop signals (a Ctrl-C reaches the whole process group): the bench
        # closes the log. Blocked across the start (a fork, or spawn's fork and exec: the mask is
        # inherited through both), so that none reaches the child before it ignores them.
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            self._process.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        child_conn.close()
        try:
            self._status = self._expect("ready")
        except BenchError:  # not even the header could be written: no run, and no half a log
            self._process.join(timeout=SYNC_TIMEOUT_S)
            self._conn.close()
            self.discard()
            raise
        # one queue per kind, appended to with the journal's record (see _journaled): the acquisition path
        # pays the record's encoding, one write and one append
        self._lock = threading.Lock()  # the journal's order is the queues': a batch holds records 0 .. through - 1
        self._queue: collections.deque = collections.deque()  # events, metadata, attachments, metrics
        self._put_other = self._journaled("other", self._queue)
        self._frames: dict[str, collections.deque] = {}
        self._ema: collections.deque = collections.deque()
        self._load: collections.deque = collections.deque()
        # the listener's on_ema and on_load: bound appends (see _bounded), set per instance
        self.on_ema = self.on_ema_columns = self._bounded(self._ema, self._journaled("ema", self._ema))
        self.on_load = self.on_load_columns = self._bounded(self._load, self._journaled("load", self._load))
        self._send_lock = threading.Lock()
        self._unanswered = 0  # batches handed over that the writer has not yet said are written
        self._stop = threading.Event()
        self._wake = threading.Event()  # the sender's alarm: stop, or a queue past its bound
        self._taken = threading.Condition()  # notified after every batch taken: producers held back wait on it
        self.holding_back = 0  # producers waiting now: telemetry is late because of the log, not the link
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    @property
    def messages_written(self) -> int:
        return self._status["messages_written"]

    @property
    def frames_written(self) -> int:
        return self._status["frames_written"]

    @property
    def cpu_s(self) -> float:
        """CPU time of the writer process (at the last sync, or in all once closed)."""
        return self._status["cpu_s"]

    def _expect(self, what: str) -> dict:
        if not self._conn.poll(SYNC_TIMEOUT_S):
            raise self._fail(f"the log writer did not answer within {SYNC_TIMEOUT_S:g} s")
        try:
            kind, status = self._conn.recv()
        except (EOFError, OSError):
            raise self._fail(self._writer_gone()) from None
        if status.get("error"):
            raise self._fail(status["error"])
        if kind != what:
            raise self._fail(f"the log writer said '{kind}', expected '{what}'")
        return status

    def _fail(self, reason: str) -> BenchError:
        """The first failure is the run's: kept in ``error``, told to ``on_failure`` (the runner aborts)."""
        if self.error is None:
            self.error = reason
            if self.on_failure is not None:
                self.on_failure(f"the run log '{self.path}' could not be written: {reason}")
        return BenchError(f"the run log '{self.path}' could not be written: {self.error}")

    def _writer_gone(self) -> str:
        """Why the pipe broke: the writer's last words if it left any (its failure), else how it ended."""
        try:
            if self._conn.poll(0):
                _, status = self._conn.recv()
                if status.get("error"):
                    return status["error"]
        except (EOFError, OSError):
            pass
        self._process.join(timeout=1.0)
        code = self._process.exitcode
        how = "still running" if code is None else (f"killed by signal {-code}" if code < 0 else f"exit code {code}")
        return f"the log writer process is gone ({how})"

    def check(self) -> None:
        """Is everything so far on disk, and is the writer well? Raises BenchError if not: a run that
        cannot be recorded must not move."""
        self.sync()

    # --- producers: any thread; an item costs its journal record's write (a read's, or a few kilobytes') and an append
    def attach(self, link: Link, bus: str) -> None:
        """Record every frame that crosses ``link``, both directions."""
        put = self._journaled(("frames", bus), self._frames.setdefault(bus, collections.deque()))
        link.add_tap(put, block_tap=put)  # a read's frames as one block where the link reads blocks

    def _journaled(self, key, queue: collections.deque):
        """An append to ``queue`` of an item, after its record in the journal (bench/journal.py). A journal
        that cannot be written fails the run as the log would (a full disk): a run that cannot be
        recorded must not move."""
        append = queue.append
        encode = journal.encode

        def put(item) -> None:
            record = encode(key, item) if self._journal is not None else None
            lost = None
            with self._lock:
                if record is not None and self._journal is not None:
                    try:
                        self._journal.append(record)
                    except OSError as err:
                        lost = self._journal_lost(err)
                append(item)
            if lost:
                self._fail(lost)
        return put

    def _journal_lost(self, err: OSError) -> str:
        """Under ``_lock``: no more journal (what it holds stays); the reason, for ``_fail`` once unlocked."""
        self.journal_error = mcapwriter.write_error(err)
        self._journal.abandon()
        self._journal = None
        return f"its journal '{journal.beside(self.path)}' could not be written: {self.journal_error}"

    # on_ema(sample) and on_load(sample): see _bounded

    def _bounded(self, queue: collections.deque, put):
        """``put`` (to ``queue``), then a wait while ``queue`` holds more than BACKLOG_SAMPLES: back-pressure
        on the link's reader, so that a device running as fast as possible runs no further ahead of the
        log than that (memory; the journal keeps what a kill would find here). In real time the writer
        keeps up and it never waits."""

        def add(sample) -> None:
            """A sample, or a block of them (columns: bench/listener.py's on_ema_columns)."""
            put(sample)
            if len(queue) > BACKLOG_SAMPLES or (type(sample) is dict and _samples(queue) > BACKLOG_SAMPLES):
                self._wake.set()  # the sender takes them now, not at its next cycle
                deadline = time.monotonic() + BACKLOG_WAIT_S
                with self._taken:
                    self.holding_back += 1
                    try:
                        while _samples(queue) > BACKLOG_SAMPLES and self.error is None and not self._stop.is_set():
                            remaining = deadline - time.monotonic()
                            if remaining <= 0:
                                break
                            self._taken.wait(remaining)
                    finally:
                        self.holding_back -= 1
        return add

    def on_start(self, start: RunStart) -> None:
        """The run's controller names the EMA's message types (bench/schemas.py); told before START."""
        if start.controller:
            self._put_other(("controller", start.controller))

    def on_event(self, event: Event) -> None:
        self._put_other(("event", event.source, event.kind, event.detail, event.state, event.host_time_ns,
                            event.t_s))

    def on_end(self, end: RunEnd) -> None:
        """The metrics as the runner judged them (none: a run that measured nothing logs none)."""
        if end.metrics:
            self._put_other(("metrics", dict(end.metrics), end.passed, end.end_cause, time.time_ns()))

    def metadata(self, name: str, data: dict) -> None:
        self._put_other(("metadata", name, {str(k): str(v) for k, v in data.items()}))

    def attachment(self, name: str, media_type: str, data: bytes) -> None:
        self._put_other(("attachment", name, media_type, bytes(data), time.time_ns()))

    def scope(self, meta: dict, t_s, channels: dict) -> None:
        """The scope's capture (bench/scope_data.py): its description as metadata, each sample on ``/ema/scope``."""
        self.metadata("scope", meta)
        self._put_other(("scope", [float(t) for t in t_s], {k: [float(v) for v in vals] for k, vals in channels.items()},
                            time.time_ns()))

    def sync(self) -> None:
        """Wait until everything queued so far is in the file (a chunk closed and flushed)."""
        if self.error is not None:
            raise self._fail(self.error)
        with self._send_lock:  # the sender thread reads the pipe too, between batches
            try:
                self._send("sync")
            except OSError:
                raise self._fail(self._writer_gone()) from None
            self._status = self._expect("synced")

    # --- the sender thread
    def _run(self) -> None:
        wait_s = BATCH_S
        while True:
            self._wake.wait(wait_s)
            self._wake.clear()
            if self._stop.is_set():
                break
            try:
                with self._send_lock:
                    span_s = self._send("batch")
                    if not self._unanswered and self._conn.poll(0):  # unasked, the writer speaks only of a failure
                        self._expect("nothing")
            except OSError:
                self._fail(self._writer_gone())
                return
            except BenchError:
                return
            # as fast as possible the device's clock outruns the wall's: batch on device time
            wait_s = min(BATCH_S, max(MIN_BATCH_S, wait_s * BATCH_DEVICE_S / span_s)) if span_s > 0 else BATCH_S

    def _send(self, kind: str) -> float:
        """Hand over what is queued (call with ``_send_lock`` held), once the writer has said that the last
        batch is written (or failed: raises BenchError); returns the device time it spans."""
        while self._unanswered >= (OUTSTANDING if kind == "batch" else 1):
            self._unanswered -= 1
            self._status = self._expect("written")
        with self._lock:  # every queued item with a record before ``through``, none after
            other, ema, load = _take(self._queue), _take(self._ema), _take(self._load)
            frames = {bus: _take(q) for bus, q in self._frames.items()}
            through, lost = 0, None
            if self._journal is not None:
                through = self._journal.records
                try:
                    self._journal.flush()  # the few small records gathered since the last write
                    self._journal.release(self._status.get("durable", 0))
                    self._journal.rotate()
                except OSError as err:
                    lost = self._journal_lost(err)
        if lost:  # the batch still goes: the log may yet be written
            self._fail(lost)
        with self._taken:
            self._taken.notify_all()
        taken = batch.batch(other, ema, load, frames, through)
        if kind != "batch" or other or ema or load or any(frames.values()):
            self._conn.send_bytes(pickle.dumps((kind, taken), protocol=pickle.HIGHEST_PROTOCOL))
            self._unanswered += kind == "batch"
        ema = taken["ema"]
        if len(ema) < 2:
            return 0.0
        return float(ema["t_s"][-1] - ema["t_s"][0]) if type(ema) is not list else ema[-1][T_S] - ema[0][T_S]

    # --- lifetime
    @property
    def backlog(self) -> int:
        return len(self._queue) + len(self._ema) + len(self._load) + sum(len(q) for q in self._frames.values())

    def close(self) -> None:
        """Write what is queued, the summary and the footer; the file is complete. Twice is harmless.
        If the log could not be written, ``error`` says why (the file holds what reached the disk)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._wake.set()
        self._thread.join()
        try:
            if self.error is None or self.journal_error is not None:  # a writer still well is told to finish
                with self._send_lock:
                    self._send("close")
                    self._status = self._expect("closed")
        except (OSError, BenchError) as err:
            if self.error is None:
                self._fail(self._writer_gone() if isinstance(err, OSError) else str(err))
        finally:
            self._process.join(timeout=SYNC_TIMEOUT_S)
            self._conn.close()
            with self._lock:
                if self._journal is not None:
                    if self.error is None:  # the log is complete: the journal repeats it
                        self._journal.remove()
                    else:  # what the log lacks may be there: bench recover reads it
                        try:
                            self._journal.close()
                        except OSError:  # its last few records could not be written: the rest stays
                            self._journal.abandon()
                    self._journal = None  # an item after the close (a late frame) is not journaled


    def discard(self) -> None:
        """Remove the log of a run refused because it could not be written (nothing moved): a file is
        whole or absent. Only then: a log that was written, even cut short, is kept."""
        if getattr(self, "_journal", None) is not None:
            self._journal.abandon()
        journal.remove_beside(self.path)
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass
        except OSError as err:  # the refusal's own line says more than this would
            self.error = f"{self.error}; and its remains could not be removed: {err.strerror or err}"


def _samples(queue: collections.deque) -> int:
    """Samples queued: a block counts its samples (a copy of the deque, made at once, as the sender takes from it)."""
    return sum(len(item["t_s"]) if type(item) is dict else 1 for item in list(queue))


def _take(queue: collections.deque) -> list:
    """What is in ``queue`` now (producers may go on appending)."""
    return [queue.popleft() for _ in range(len(queue))]
