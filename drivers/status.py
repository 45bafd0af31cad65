"""What a device says about itself: its identity, its latest status (waited on), and its events.

A device sends STATUS every 100 ms and at once on every change; :class:`StatusWatch` keeps the latest,
lets a caller wait for a state, and turns changes, faults, aborts seen on the bus and trouble on the
transport into :class:`DeviceEvent` values for listeners (the runner's monitors, the recorder).
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

from . import catalogue
from .catalogue import AbortReason, DeviceType, Fault, State, StopCause
from .errors import DeviceTimeoutError, ProtocolError
from .transport import Frame

ABORT_SOURCES = {catalogue.NODE_HOST: "host", catalogue.NODE_EMA: "ema", catalogue.NODE_LOAD_SIM: "load_sim"}


@dataclass(frozen=True)
class Identity:
    device_type: DeviceType
    protocol: tuple[int, int]
    hw_revision: int
    serial_number: int


@dataclass(frozen=True)
class Status:
    state: State
    fault: Fault
    firmware: tuple[int, int, int]
    boot_counter: int
    stop_cause: StopCause
    host_time_ns: int

    @property
    def firmware_version(self) -> str:
        return ".".join(str(v) for v in self.firmware)


class DeviceEvent(NamedTuple):
    """A state change, a fault, an abort seen on the bus, or trouble on the transport."""

    kind: str  # "state", "fault", "abort", "transport"
    detail: str
    host_time_ns: int


def decode(kind, value: int):
    """``value`` as a member of the enumeration ``kind``; a code the catalogue does not define is a ProtocolError."""
    try:
        return kind(value)
    except ValueError:
        raise ProtocolError(f"expected a {kind.__name__} code, but got {value}") from None


class StatusWatch:
    """The latest status of one device (``label`` on ``where``), and its events."""

    def __init__(self, label: str, where: str):
        self.label = label
        self.where = where
        self.status: Status | None = None
        self.events: collections.deque[DeviceEvent] = collections.deque(maxlen=1000)
        self._cond = threading.Condition()
        self._listeners: list[Callable[[DeviceEvent], None]] = []

    def forget(self) -> None:
        """Wait for a fresh status from now on (a device identified again may have rebooted)."""
        self.status = None

    def wait(self, predicate: Callable[[Status], bool], timeout_s: float, what: str) -> Status:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self.status is None or not predicate(self.status):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    seen = f" (last: {self.status.state.name.lower()})" if self.status else ""
                    raise DeviceTimeoutError(f"{self.label} on {self.where} did not report {what}{seen} in time")
                self._cond.wait(remaining)
            return self.status

    def add_listener(self, listener: Callable[[DeviceEvent], None]) -> None:
        self._listeners.append(listener)

    def emit(self, kind: str, detail: str) -> None:
        event = DeviceEvent(kind, detail, time.time_ns())
        self.events.append(event)
        for listener in self._listeners:
            listener(event)

    def state_note(self) -> str:
        """`` in state armed``: what a refusal's message adds when the state is known."""
        return f" in state {self.status.state.name.lower()}" if self.status is not None else ""

    # --- handlers for the link's reader thread
    def on_status(self, values: tuple, frame: Frame) -> None:
        state, fault, major, minor, patch, boot, stop = values
        new = Status(decode(State, state), decode(Fault, fault), (major, minor, patch), boot, decode(StopCause, stop),
                     frame.host_time_ns)
        old = self.status
        with self._cond:
            self.status = new
            self._cond.notify_all()
        if old is not None and new.state != old.state:
            self.emit("state", f"{old.state.name.lower()} -> {new.state.name.lower()}"
                      + (f" ({new.stop_cause.name.lower()})" if new.stop_cause != StopCause.NONE else ""))
        if new.fault != Fault.NONE and (old is None or old.fault != new.fault):
            self.emit("fault", new.fault.name.lower())

    def on_abort(self, values: tuple, frame: Frame) -> None:
        source, reason = values
        self.emit("abort", f"from {ABORT_SOURCES.get(source, source)}: {decode(AbortReason, reason).name.lower()}")

    def on_transport_event(self, event) -> None:
        self.emit("transport", f"{event.kind}: {event.detail}")
