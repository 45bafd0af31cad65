"""A ``Link`` is a transport plus the message catalogue: one reader thread, frames routed by ID.

Everything that talks over a transport does so through its link, host clients and virtual devices
alike, so that two clients can share one CAN bus and every frame in either direction passes one
place where a recorder can tap it. Handlers run on the reader thread and must be quick.
"""

from __future__ import annotations

import collections
import itertools
import os
import threading
import time
from collections.abc import Sequence
from typing import Any, Callable

from . import catalogue
from .codec import Codec, MessageCodec
from .errors import CodecError, TransportError
from .stalls import CLOCK
from .transport import Frame, FrameBlock, Transport, TransportEvent, frames_of

FrameHandler = Callable[[tuple, Frame], None]  # (decoded values, raw frame)
RawTap = Callable[[Frame], None]  # every frame, rx and tx (``frame.is_rx`` tells which)
# (frames, values, decoded, start, stop): frames start..stop of a read, all of the messages subscribed for
BlockHandler = Callable[[FrameBlock, Any, Any, int, int], None]

_CODEC: Codec | None = None
HEARTBEAT_RT_PRIORITY = 11  # SCHED_RR, one above the run's threads (bench/priority.py): the beat comes first


def _raise_priority(priority: int | None) -> str:
    """The calling thread to SCHED_RR ``priority`` if allowed; returns what it got, in words."""
    if priority is None or not hasattr(os, "sched_setscheduler"):
        return "normal"
    try:
        os.sched_setscheduler(threading.get_native_id(), os.SCHED_RR, os.sched_param(priority))
    except OSError as err:
        return f"normal ({err.strerror})"
    return f"SCHED_RR {priority}"


def default_codec() -> Codec:
    """The codec of drivers/ema_bench.dbc, built once per process."""
    global _CODEC
    if _CODEC is None:
        _CODEC = Codec(catalogue.summary())
    return _CODEC


class Link:
    def __init__(self, transport: Transport, codec: Codec | None = None, *, owns_transport: bool = True,
                 local_echo: bool = False, autostart: bool = True):
        """``local_echo``: frames sent here also reach this link's own handlers, as they would reach
        another node on the bus (for two virtual devices sharing one adapter). ``autostart``: start the
        reader thread on the first subscription (else call :meth:`start`)."""
        self.transport = transport
        self.codec = codec or default_codec()
        self.owns_transport = owns_transport
        self.local_echo = local_echo
        self.autostart = autostart
        self._handlers: dict[int, list[FrameHandler]] = {}
        self._taps: list[RawTap] = []
        self._block_taps: list[tuple[RawTap, Callable[[FrameBlock], None]]] = []  # (tap, its block form)
        self._block_handlers: list[BlockHandler] = []
        self._owner = None  # frame ID -> index into _block_handlers, -1: none (an array, once there is one)
        self._tables = None  # the codec's, for drivers/blockcodec.py
        self._event_handlers: list[Callable[[TransportEvent], None]] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.frames_rx = 0
        self.frames_tx = 0
        self.unknown_frames = 0  # IDs not in the catalogue (skipped)
        self.bad_frames = 0  # known IDs whose data did not decode (wrong length)
        # counted by exception type, not kept: a noisy bus must not grow memory without bound
        self.handler_errors: collections.Counter[type] = collections.Counter()
        self.last_handler_error: BaseException | None = None
        self.host_state = 0  # HOST_HEARTBEAT.host_state, set by the runner
        self._hb_users = 0
        self._hb_stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self._heartbeat_priority = ""  # what the heartbeat thread's scheduling became ("SCHED_RR 11", "normal (...)")
        self._hb_settled = threading.Event()  # set once the heartbeat thread has settled how it beats
        transport.on_event = self._on_event

    @property
    def name(self) -> str:
        return self.transport.name

    @property
    def heartbeat_priority(self) -> str:
        """How the heartbeat is sent, in words ("SCHED_RR 11, without the interpreter lock"); while the beat is
        starting, waits (at most 1 s) until it has settled that (drivers/heartbeat.py's loop, or not)."""
        if self._hb_thread is not None:
            self._hb_settled.wait(1.0)
        return self._heartbeat_priority

    def wait_for_reader(self, max_s: float, min_s: float = 0.0) -> None:
        """Wait, at most ``max_s``, while the medium holds input this link's reader has not taken yet (and at
        least ``min_s``): before a timeout calls the far end quiet, what it sent in time and is waiting on the
        line because this process's reader ran late must be heard (drivers/stalls.py for why it runs late)."""
        start = time.monotonic()
        while True:
            elapsed = time.monotonic() - start
            if elapsed >= max_s:
                return
            if elapsed >= min_s and not self.transport.unread():
                return
            time.sleep(0.001)

    # --- subscription
    def subscribe(self, message: str, handler: FrameHandler) -> None:
        frame_id = self.codec[message].frame_id
        with self._lock:
            self._handlers.setdefault(frame_id, []).append(handler)
        if self.autostart:
            self.start()

    def unsubscribe(self, message: str, handler: FrameHandler) -> None:
        frame_id = self.codec[message].frame_id
        with self._lock:
            handlers = self._handlers.get(frame_id, [])
            if handler in handlers:
                handlers.remove(handler)

    def subscribe_block(self, messages: Sequence[str], handler: BlockHandler) -> None:
        """Route runs of ``messages``' frames, as a read brings them, to ``handler`` at once (where the transport reads
        blocks: a serial line), with every frame's signals decoded (drivers/blockcodec.py); one frame at a time
        otherwise: subscribe the messages one by one too. Loads the compiled path now, not under a run's read."""
        if not hasattr(self.transport, "recv_block"):
            return
        import numpy as np

        from . import blockcodec

        blockcodec.kernels()
        with self._lock:
            if self._owner is None:
                self._tables = blockcodec.tables(self.codec)
                self._owner = np.full(0x800, -1, np.int64)
            self._block_handlers.append(handler)
            for message in messages:
                self._owner[self.codec[message].frame_id] = len(self._block_handlers) - 1

    def add_tap(self, tap: RawTap, block_tap: Callable[[FrameBlock], None] | None = None) -> None:
        """``tap`` sees every frame; a read's frames as one block go to ``block_tap`` instead, if given."""
        self._taps.append(tap)
        if block_tap is not None:
            self._block_taps.append((tap, block_tap))

    def remove_tap(self, tap: RawTap) -> None:
        if tap in self._taps:
            self._taps.remove(tap)
        self._block_taps = [pair for pair in self._block_taps if pair[0] != tap]

    def add_event_handler(self, handler: Callable[[TransportEvent], None]) -> None:
        self._event_handlers.append(handler)

    # --- sending
    def send(self, message: str | MessageCodec, values: Sequence[Any]) -> None:
        codec = message if isinstance(message, MessageCodec) else self.codec[message]
        data = codec.encode(values)
        self.transport.send(codec.frame_id, data)
        self.frames_tx += 1
        if self._taps or self.local_echo:
            frame = Frame(codec.frame_id, data, time.time_ns(), False)
            for tap in self._taps:
                tap(frame)
            if self.local_echo:
                for handler in list(self._handlers.get(codec.frame_id, ())):
                    handler(codec.decode(data), frame)

    def send_encoded(self, frames: list[tuple[int, bytes]]) -> None:
        """Frames already encoded, in one write where the medium allows (the telemetry path)."""
        self.transport.send_many(frames)
        self.frames_tx += len(frames)
        if self._taps:
            now = time.time_ns()
            for frame_id, data in frames:
                frame = Frame(frame_id, data, now, False)
                for tap in self._taps:
                    tap(frame)

    def send_blob(self, ids, blob, offsets) -> None:
        """Frames encoded at once (drivers/blockcodec.py ``encode``), in one write where the medium allows."""
        self.transport.send_blob(ids, blob, offsets)
        self.frames_tx += len(ids)
        if self._taps:
            now = time.time_ns()
            for frame_id, data in frames_of(ids, blob, offsets):
                frame = Frame(frame_id, data, now, False)
                for tap in self._taps:
                    tap(frame)

    # --- the host heartbeat: one per link, however many clients share it
    def acquire_heartbeat(self, period_s: float) -> None:
        with self._lock:
            self._hb_users += 1
            if self._hb_thread is None:
                self._hb_stop.clear()
                self._hb_settled.clear()
                self._hb_thread = threading.Thread(target=self._beat, args=(period_s,), name=f"heartbeat {self.name}",
                                                   daemon=True)
                self._hb_thread.start()

    def release_heartbeat(self) -> None:
        with self._lock:
            self._hb_users = max(self._hb_users - 1, 0)
            thread = self._hb_thread if self._hb_users == 0 else None
            if thread is not None:
                self._hb_thread = None
                self._hb_stop.set()
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=1.0)

    def _beat(self, period_s: float) -> None:
        priority = _raise_priority(HEARTBEAT_RT_PRIORITY)
        # ctypes, and llvmlite for a line that is a descriptor: imported on this thread, when used
        from . import heartbeat

        native = None if self.local_echo else heartbeat.native_beat(
            self.transport, self.codec["HOST_HEARTBEAT"], max(catalogue.HostState) + 1, period_s)
        self._heartbeat_priority = priority + (", without the interpreter lock" if native is not None else "")
        self._hb_settled.set()
        if native is not None:  # a file descriptor: beats that no holder of the interpreter's lock can hold up
            native.serve(self._hb_stop, lambda: int(self.host_state), self._beat_sent, lambda why: self._on_event(
                TransportEvent("io_error", f"heartbeat not sent: {why}", time.time_ns())))
            return
        counter = 0
        failing = False
        while True:
            deadline = CLOCK.deadline(period_s)
            stopping = self._hb_stop.wait(period_s)
            CLOCK.woke(deadline)  # woken late: the process did not run (drivers.stalls), its timeouts discount it
            if stopping:
                return
            try:
                self.send("HOST_HEARTBEAT", (counter, int(self.host_state)))
                failing = False
            except (TransportError, OSError) as err:
                if not failing:  # say it once, keep trying
                    self._on_event(TransportEvent("io_error", f"heartbeat not sent: {err}", time.time_ns()))
                failing = True
            counter = (counter + 1) & 0xFF

    def _beat_sent(self, time_ns: int, data: bytes) -> None:
        """A heartbeat the compiled loop wrote (drivers/heartbeat.py), counted and shown to the taps."""
        self.frames_tx += 1
        frame = Frame(self.codec["HOST_HEARTBEAT"].frame_id, data, time_ns, False)
        for tap in self._taps:
            tap(frame)

    # --- the reader thread
    def start(self) -> None:
        with self._lock:
            if self._thread is None and not self._stop.is_set():
                self._thread = threading.Thread(target=self._run, name=f"link {self.name}", daemon=True)
                self._thread.start()

    def _run(self) -> None:
        recv_many = self.transport.recv_many
        recv_block = getattr(self.transport, "recv_block", None)
        while not self._stop.is_set():
            try:
                got = recv_block(0.05) if recv_block is not None and self._block_handlers else recv_many(0.05)
            except TransportError:
                if self._stop.is_set() or self.transport.closed:
                    return
                raise
            if isinstance(got, FrameBlock):
                self._dispatch_block(got)
            else:
                self._dispatch(got)

    def _dispatch(self, frames: list[Frame], tapped: bool = False) -> None:
        """Frames one by one: taps (unless ``tapped``), decode, handlers."""
        self.frames_rx += 0 if tapped else len(frames)
        by_id = self.codec.by_id
        handlers = self._handlers
        taps = () if tapped else self._taps
        for frame in frames:
            for tap in taps:
                tap(frame)
            codec = by_id.get(frame.arbitration_id)
            if codec is None:
                self.unknown_frames += 1
                continue
            subscribers = handlers.get(frame.arbitration_id)
            if not subscribers:
                continue
            try:
                values = codec.decode(frame.data)
            except CodecError:
                self.bad_frames += 1
                continue
            self._call(subscribers, values, frame)

    def _call(self, subscribers, values, frame) -> None:
        for handler in subscribers:
            try:
                handler(values, frame)
            except Exception as err:  # a broken handler must not kill the reader thread
                self.handler_errors[type(err)] += 1
                self.last_handler_error = err

    def _dispatch_block(self, block: FrameBlock) -> None:
        """A read's frames: taps, then each run of frames a block handler takes to it at once, the rest one by one."""
        from . import blockcodec

        n = len(block.ids)
        self.frames_rx += n
        block_taps = self._block_taps
        for _, block_tap in block_taps:
            block_tap(block)
        frame_taps = [tap for tap in self._taps if not any(tap == t for t, _ in block_taps)]
        if frame_taps:
            for frame in block.frames():
                for tap in frame_taps:
                    tap(frame)
        values, decoded = blockcodec.decode(self._tables, block.ids, block.data, block.lens)
        owner = self._owner[block.ids]
        cuts = [0, *(owner[1:] != owner[:-1]).nonzero()[0] + 1, n]
        for start, stop in itertools.pairwise(cuts):
            start, stop = int(start), int(stop)
            which = int(owner[start])
            if which < 0:
                self._dispatch(block.frames(start, stop), tapped=True)
                continue
            try:
                self._block_handlers[which](block, values, decoded, start, stop)
            except Exception as err:  # as a frame handler's: counted, the reader goes on
                self.handler_errors[type(err)] += 1
                self.last_handler_error = err

    def frame_values(self, block: FrameBlock, i: int) -> tuple[tuple | None, Frame]:
        """Frame ``i`` of a block and its signals as the generated decode gives them (None: it does not decode,
        counted in ``bad_frames``): a block handler's way to take a frame one at a time."""
        frame = block.frame(i)
        try:
            return self.codec.by_id[frame.arbitration_id].decode(frame.data), frame
        except CodecError:
            self.bad_frames += 1
            return None, frame

    def _on_event(self, event: TransportEvent) -> None:
        for handler in self._event_handlers:
            handler(event)

    def close(self) -> None:
        """Stop the reader thread and (if owned) shut the transport down; safe to call twice."""
        self._stop.set()
        with self._lock:
            hb, self._hb_thread = self._hb_thread, None
        self._hb_stop.set()
        if hb is not None:
            hb.join(timeout=1.0)
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)
        if self.owns_transport:
            self.transport.shutdown()

    def __enter__(self) -> "Link":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
