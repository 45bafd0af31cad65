"""The virtual EMA's scope firmware: SCOPE_SET, SCOPE_REQUEST (status, upload, clear) and the ISO-TP upload.

The capture itself is sim_backend/capture.py; this module is its protocol (docs/protocol.md, "Scope").
An upload request starts a short-lived sender thread for that one block (a newer request cancels it),
so that the link's reader thread stays free to deliver the host's flow-control frames.
"""

from __future__ import annotations

import threading

from drivers import scope
from drivers.catalogue import AccessStatus, State, f32
from drivers.scope_transfer import BlockTransferError, IsoTpEndpoint
from drivers.transport import Frame

from .capture import Capture

SEND_TIMEOUT_S = 5.0  # one block: far more than 4 kB takes on any medium we run on
WRITABLE = (State.IDLE, State.SAFE, State.FAULT)  # the capture of a faulted run must stay readable and resettable


class ScopeServer:
    def __init__(self, device) -> None:
        """``device``: the VirtualEma (its link, state, lock and off-bus flag)."""
        self.device = device
        self.capture = Capture()
        self.controller = "cnftsmc"
        self._sender: threading.Thread | None = None
        self._cancel = threading.Event()
        self._losses: list[int] = []  # frame index to leave out of each of the next transfers (tests)
        self._transfer_start = 0
        self.transfers = 0
        self.transfer = IsoTpEndpoint(device.link, "EMA_SCOPE_DATA", "EMA_SCOPE_FLOW", drop=self._lost)
        self._subscriptions = [("EMA_SCOPE_SET", device._unless_off_bus(self._on_set)),
                               ("EMA_SCOPE_REQUEST", device._unless_off_bus(self._on_request))]
        for message, handler in self._subscriptions:
            device.link.subscribe(message, handler)

    # --- tests: a lossy medium
    def lose_frame(self, index: int, transfers: int = 1) -> None:
        """Leave frame ``index`` (from 0: the first frame) out of each of the next ``transfers`` block transfers."""
        self._losses.extend([index] * transfers)

    def _lost(self, n: int) -> bool:
        if self.device.off_bus:
            return True
        return bool(self._losses) and n - self._transfer_start == self._losses[0]

    # --- the run (called by the VirtualEma with its lock held)
    def arm(self, controller: str, current_loop_hz: float) -> None:
        self._stop_sender()
        self.controller = controller
        self.capture.arm(controller, current_loop_hz)

    # --- handlers (the link's reader thread)
    def _on_set(self, values: tuple, frame: Frame) -> None:
        field, value = values
        d = self.device
        with d._lock:
            known = field in {int(f) for f in scope.field_enum()}
            if not known:
                status, stored = AccessStatus.UNKNOWN_INDEX, 0.0
            elif d.state not in WRITABLE:
                status, stored = AccessStatus.WRONG_STATE, self.capture.config[field]
            elif not self.capture.acceptable(field, f32(value)):
                status, stored = AccessStatus.INVALID_VALUE, self.capture.config[field]
            else:
                self._stop_sender()
                status, stored = AccessStatus.OK, f32(value)
                self.capture.set(field, stored)
            d._send("EMA_SCOPE_ACK", (field, float(stored), int(status)))

    def _on_request(self, values: tuple, frame: Frame) -> None:
        command, block = values
        commands = scope.command_enum()
        d = self.device
        with d._lock:
            if command == commands.STATUS:
                self._status(AccessStatus.OK)
            elif command == commands.CLEAR:
                if d.state in WRITABLE:
                    self._stop_sender()
                    self.capture.clear()
                    self._status(AccessStatus.OK)
                else:
                    self._status(AccessStatus.WRONG_STATE)
            elif command == commands.UPLOAD:
                if d.state not in WRITABLE or self.capture.state != "complete":
                    self._status(AccessStatus.WRONG_STATE)
                elif block >= self.blocks:
                    self._status(AccessStatus.INVALID_VALUE)
                else:
                    self._start_sender(block)
            else:
                self._status(AccessStatus.UNKNOWN_INDEX)

    @property
    def blocks(self) -> int:
        c = self.capture
        if c.state != "complete":
            return 0
        return scope.block_count(len(c.samples()), len(c.names))

    def _status(self, status: AccessStatus) -> None:
        c = self.capture
        held = len(c.samples()) if c.state in ("complete", "untriggered") else 0
        self.device._send("EMA_SCOPE_STATUS", (_STATE_CODE[c.state](), int(status), self.blocks,
                                               len(c.channel_codes), held, c.trigger_index))

    # --- the upload
    def block(self, index: int) -> bytes:
        c = self.capture
        data = c.samples()
        per = scope.block_samples(len(c.names))
        first = index * per
        part = data[first:first + per]
        payload = part.astype("<i2").tobytes()
        codes = c.channel_codes
        header = scope.BlockHeader(
            len(codes), index, self.blocks, len(data), first, len(part), c.trigger_index, c.trigger_kind,
            c.decimation, c.first_period, c.current_loop_hz,
            tuple(codes + [scope.NO_CHANNEL] * (scope.MAX_CHANNELS - len(codes))),
            tuple(c.scales + [0.0] * (scope.MAX_CHANNELS - len(codes))), scope.crc32(payload))
        return scope.pack_block(header, payload)

    def _start_sender(self, index: int) -> None:
        self._stop_sender()
        payload = self.block(index)
        self._cancel = threading.Event()
        self._sender = threading.Thread(target=self._send_block, args=(payload, self._cancel),
                                        name="VirtualEma scope upload", daemon=True)
        self._sender.start()

    def _send_block(self, payload: bytes, cancel: threading.Event) -> None:
        self.transfer.flush()
        self._transfer_start = self.transfer.frames_sent
        try:
            self.transfer.send(payload, SEND_TIMEOUT_S, cancel)
        except BlockTransferError:
            pass  # the host sees the block incomplete and asks again (or reports it)
        finally:
            if self._losses:
                self._losses.pop(0)
            self.transfers += 1

    def _stop_sender(self) -> None:
        sender = self._sender
        if sender is not None and sender is not threading.current_thread():
            self._cancel.set()
            sender.join(timeout=2.0)
        self._sender = None

    def close(self) -> None:
        self._stop_sender()
        for message, handler in self._subscriptions:
            self.device.link.unsubscribe(message, handler)
        self.transfer.close()


def _code(name: str):
    return lambda: int(scope.state_enum()[name.upper()])


_STATE_CODE = {name: _code(name) for name in ("off", "configured", "armed", "triggered", "complete", "untriggered")}
