"""``ScopeClient``: the EMA's scope from the host: configuration fields with acknowledgement, status, one block.

It shares the EMA client's link (the scope's messages are the EMA's) and is a separate object, so that
the EMA client stays what it was for firmware without a scope. Retrying a lost block is the caller's
decision (bench/scope.py); here a request either yields a checked block or raises.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

from . import scope
from .catalogue import AccessStatus
from .device import _same_f32, f32
from .errors import DeviceError, DeviceTimeoutError, DriverError, ProtocolError
from .link import Link
from .scope_transfer import IsoTpEndpoint
from .transport import Frame


@dataclass(frozen=True)
class ScopeStatus:
    state: str  # off, configured, armed, triggered, complete, untriggered
    request_status: str  # the last request's: ok, wrong_state, invalid_value, unknown_index
    blocks: int
    channels: int
    samples: int
    trigger_index: int | None


class ScopeClient:
    LABEL = "EMA scope"

    def __init__(self, link: Link, *, timeout_s: float = 0.5, drop=None):
        """``drop``: passed to the ISO-TP endpoint (tests of a lost flow-control frame)."""
        self.link = link
        self.timeout_s = timeout_s
        self._acks: queue.SimpleQueue = queue.SimpleQueue()
        self._status: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._subscriptions = [("EMA_SCOPE_ACK", lambda v, f: self._acks.put(v)),
                               ("EMA_SCOPE_STATUS", self._on_status)]
        for message, handler in self._subscriptions:
            link.subscribe(message, handler)
        self.transfer = IsoTpEndpoint(link, "EMA_SCOPE_FLOW", "EMA_SCOPE_DATA", drop=drop)

    def _on_status(self, values: tuple, frame: Frame) -> None:
        self._status.put(values)

    # --- configuration
    def configure(self, fields: Sequence[tuple[int, float]]) -> dict[int, float]:
        """Set each (field, value) in the order given (the device checks each against what is set already)
        and check the stored float32; a refusal is a DeviceError naming the field and the device's reason."""
        names = scope.field_enum()
        stored = {}
        with self._lock:
            for field, value in fields:
                if not math.isfinite(value):
                    raise DriverError(f"scope field '{names(field).name.lower()}' must be finite, but got {value!r}")
                _drain(self._acks)
                self.link.send("EMA_SCOPE_SET", (int(field), float(value)))
                got_field, got, status = self._await(self._acks, lambda v: v[0] == int(field),
                                                     f"acknowledgement of scope field '{names(field).name.lower()}'")
                if status != AccessStatus.OK:
                    reason = AccessStatus(status).name.lower()
                    raise DeviceError(f"{self.LABEL} refused field '{names(field).name.lower()}' = {value!r}: {reason}",
                                      code=reason)
                if not _same_f32(value, got):
                    raise ProtocolError(f"{self.LABEL} field '{names(field).name.lower()}': expected {f32(value)!r},"
                                        f" but got {got!r}")
                stored[int(field)] = got
        return stored

    # --- requests
    def status(self) -> ScopeStatus:
        return self._request(scope.command_enum().STATUS)

    def clear(self) -> ScopeStatus:
        """Scope off: no capture on the next run (what the host sends when a run asks for none)."""
        return self._request(scope.command_enum().CLEAR)

    def _request(self, command: int, block: int = 0) -> ScopeStatus:
        with self._lock:
            _drain(self._status)
            self.link.send("EMA_SCOPE_REQUEST", (int(command), block))
            return _status(self._await(self._status, lambda v: True, "scope status"))

    def upload_block(self, index: int, timeout_s: float) -> tuple[scope.BlockHeader, bytes]:
        """Ask for block ``index`` and receive it, checked (scope.unpack_block). A device that cannot serve it
        answers with a status (DeviceError); a lost frame is a BlockTransferError; a damaged block a ProtocolError."""
        with self._lock:
            _drain(self._status)
            self.transfer.flush()
            self.link.send("EMA_SCOPE_REQUEST", (int(scope.command_enum().UPLOAD), index))
            block = self.transfer.receive(timeout_s, stop=lambda: not self._status.empty())
            if block is None:  # the device answered with a status instead: a refusal
                refusal = _status(self._status.get_nowait())
                raise DeviceError(f"{self.LABEL} refused the upload of block {index}: {refusal.request_status}"
                                  f" (scope {refusal.state})", code=refusal.request_status)
            header, data = scope.unpack_block(block)
            if header.block_index != index:
                raise ProtocolError(f"{self.LABEL}: asked for block {index}, but got block {header.block_index}")
            return header, data

    def _await(self, box: queue.SimpleQueue, match, what: str) -> tuple:
        deadline = time.monotonic() + self.timeout_s
        while True:
            remaining = deadline - time.monotonic()
            try:
                values = box.get(timeout=remaining) if remaining > 0 else box.get_nowait()
            except queue.Empty:
                raise DeviceTimeoutError(f"{self.LABEL} on {self.link.name} sent no {what} within {self.timeout_s:g} s;"
                                         " does its firmware have the scope (protocol 1.1, docs/protocol.md)?") from None
            if match(values):
                return values

    def close(self) -> None:
        for message, handler in self._subscriptions:
            self.link.unsubscribe(message, handler)
        self.transfer.close()

    def __enter__(self) -> "ScopeClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _drain(box: queue.SimpleQueue) -> None:
    while True:
        try:
            box.get_nowait()
        except queue.Empty:
            return


def _status(values: tuple) -> ScopeStatus:
    state, status, blocks, channels, samples, trigger_index = values
    names = scope.state_enum()
    try:
        state_name = names(state).name.lower()
    except ValueError:
        raise ProtocolError(f"expected a scope state code, but got {state}") from None
    return ScopeStatus(state_name, AccessStatus(status).name.lower() if status in AccessStatus._value2member_map_
                       else str(status), blocks, channels, samples,
                       None if trigger_index == scope.NO_TRIGGER_INDEX else trigger_index)
