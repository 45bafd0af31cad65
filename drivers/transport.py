"""The one seam between the protocol and the medium: a ``Transport`` sends and receives raw frames.

Shaped after python-can's ``BusABC``: :meth:`Transport.recv` does the timeout bookkeeping once and
each medium writes only ``_send`` and ``_recv_internal``; :meth:`Transport.shutdown` is safe to call
twice. Trouble on the medium (error frames, bus-off, CRC and framing errors) is reported as
:class:`TransportEvent` values and counted, never raised from ``recv``: a noisy bus is a fact to
record, not a reason to crash the acquisition.
"""

from __future__ import annotations

import collections
import threading
import time
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Callable, NamedTuple

from .errors import TransportError

if TYPE_CHECKING:
    import numpy as np


class Frame(NamedTuple):
    """One frame as it crossed the medium.

    ``host_time_ns``: the host's clock (``time.time_ns()``, epoch) when the frame was sent or taken off the
    medium. ``interface_time_ns``: the CAN interface's own timestamp of it (python-can's, whose clock
    depends on the interface: the kernel's for socketcan, the adapter's for some), 0 where the medium has
    none (a serial line, a frame sent)."""

    arbitration_id: int
    data: bytes
    host_time_ns: int
    is_rx: bool = True
    interface_time_ns: int = 0


class FrameBlock(NamedTuple):
    """The frames one read took off the medium, as arrays (drivers/blockcodec.py): ``ids`` (int64), ``data``
    (rows of 8 bytes, the first ``lens[i]`` of row i the frame's), all received at ``host_time_ns``."""

    ids: np.ndarray
    data: np.ndarray
    lens: np.ndarray
    host_time_ns: int

    def frame(self, i: int) -> Frame:
        return Frame(int(self.ids[i]), self.data[i, :self.lens[i]].tobytes(), self.host_time_ns, True)

    def frames(self, start: int = 0, stop: int | None = None) -> list[Frame]:
        return [self.frame(i) for i in range(start, len(self.ids) if stop is None else stop)]


class TransportEvent(NamedTuple):
    """Something the medium reported: ``kind`` is one of EVENT_KINDS."""

    kind: str
    detail: str
    host_time_ns: int


EVENT_KINDS = ("error_frame", "bus_off", "bus_passive", "bus_active", "crc_error", "framing_error", "io_error")


class Transport(ABC):
    """Raw frames in and out. Thread-safe for send; ``recv`` belongs to one reader thread."""

    #: A short description for logs and error messages, e.g. ``"can virtual:bench"``.
    name: str = "transport"

    def __init__(self) -> None:
        self._send_lock = threading.Lock()
        self._closed = False
        self.events: collections.deque[TransportEvent] = collections.deque(maxlen=1000)
        self.event_counts: collections.Counter[str] = collections.Counter()
        self.on_event: Callable[[TransportEvent], None] | None = None

    # --- the public surface, written once
    def send(self, arbitration_id: int, data: bytes) -> None:
        if self._closed:
            raise TransportError(f"{self.name}: send on a closed transport")
        with self._send_lock:
            self._send(arbitration_id, data)

    def send_many(self, frames: list[tuple[int, bytes]]) -> None:
        """Several frames in order; one write where the medium allows (a serial line does)."""
        if self._closed:
            raise TransportError(f"{self.name}: send on a closed transport")
        with self._send_lock:
            self._send_many(frames)

    def send_blob(self, ids, blob, offsets) -> None:
        """Frames (``ids[i]``, ``blob[offsets[i]:offsets[i + 1]]``) in order (drivers/blockcodec.py's ``encode``
        gives them so); one write where the medium allows."""
        if self._closed:
            raise TransportError(f"{self.name}: send on a closed transport")
        with self._send_lock:
            self._send_blob(ids, blob, offsets)

    def recv(self, timeout: float | None = None) -> Frame | None:
        """The next frame, or None once ``timeout`` seconds pass (None: wait for ever)."""
        if self._closed:
            raise TransportError(f"{self.name}: recv on a closed transport")
        deadline = None if timeout is None else time.monotonic() + timeout
        remaining = timeout
        while True:
            frame = self._recv_internal(remaining)
            if frame is not None:
                return frame
            if deadline is not None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
            if self._closed:
                return None

    def recv_many(self, timeout: float | None = None) -> list[Frame]:
        """Every frame that is ready (at least one, or none once ``timeout`` passes): the reader's fast path."""
        frame = self.recv(timeout)
        return [] if frame is None else [frame]

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._shutdown()

    @property
    def closed(self) -> bool:
        return self._closed

    def unread(self) -> int | None:
        """Input the medium holds that no ``recv`` has taken yet (bytes or frames); None where it cannot tell."""
        return None

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name}{' closed' if self._closed else ''}>"

    # --- for subclasses
    def _report(self, kind: str, detail: str = "") -> None:
        event = TransportEvent(kind, detail, time.time_ns())
        self.events.append(event)
        self.event_counts[kind] += 1
        if self.on_event is not None:
            self.on_event(event)

    @abstractmethod
    def _send(self, arbitration_id: int, data: bytes) -> None: ...

    def _send_many(self, frames: list[tuple[int, bytes]]) -> None:
        for arbitration_id, data in frames:
            self._send(arbitration_id, data)

    def _send_blob(self, ids, blob, offsets) -> None:
        self._send_many(frames_of(ids, blob, offsets))

    @abstractmethod
    def _recv_internal(self, timeout: float | None) -> Frame | None:
        """Wait at most ``timeout`` for one frame; may return None early (the base loops)."""

    @abstractmethod
    def _shutdown(self) -> None: ...


def frames_of(ids, blob, offsets) -> list[tuple[int, bytes]]:
    """A blob of frames (:meth:`Transport.send_blob`) as (id, data) pairs."""
    data = blob.tobytes()
    bounds = offsets.tolist()
    return [(i, data[bounds[k]:bounds[k + 1]]) for k, i in enumerate(ids.tolist())]
