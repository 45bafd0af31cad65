"""``SerialTransport``: the wire protocol's messages over a serial line (pyserial), COBS-framed with a CRC.

The line carries the same messages as CAN, frame for frame (drivers/framing.py has the envelope).
Bad bytes cost the frames they touch and are counted as ``crc_error`` and ``framing_error``
events; the receiver resynchronises at the next delimiter.
"""

from __future__ import annotations

import collections
from typing import Any

import serial

from . import blockcodec
from .errors import TransportError
from .framing import DELIMITER, MAX_DATA, Deframer, encode_frame
from .transport import Frame, FrameBlock, Transport, time

_READ_TIMEOUT_S = 0.02  # the port's own timeout; the base class loops up to the caller's
# a read this long or longer is deframed and decoded as a block (drivers/blockcodec.py): about 18 frames; below
# it numpy's cost per call is more than the frames' own in Python (a real-time read brings one sample, 5 frames)
BLOCK_MIN_BYTES = 256
BLOCK_MIN_FRAMES = 16  # and frames sent at once this many or more are enveloped in compiled code


class SerialTransport(Transport):
    """Frames on a serial port: a device path or pyserial URL, or an open port-like object."""

    def __init__(self, port: str | Any, baudrate: int = 921600, **kwargs: Any):
        super().__init__()
        if isinstance(port, str):
            try:
                port = serial.serial_for_url(port, baudrate=baudrate, timeout=_READ_TIMEOUT_S, **kwargs)
            except (serial.SerialException, ValueError, OSError) as err:
                raise TransportError(
                    f"cannot open serial port '{port}': {err}; check the path and that no other program holds it"
                ) from err
            self.name = f"serial {port.port}@{baudrate}"
        else:
            port.timeout = _READ_TIMEOUT_S
            self.name = f"serial {getattr(port, 'slave_path', getattr(port, 'port', port))}"
        self.port = port
        self._deframer = Deframer()
        self._pending: collections.deque[Frame] = collections.deque()
        try:
            self.port.write(DELIMITER)  # ends whatever partial frame the far end holds
        except (serial.SerialException, OSError) as err:
            raise TransportError(f"{self.name}: cannot write: {err}") from err

    @property
    def crc_errors(self) -> int:
        return self._deframer.crc_errors

    @property
    def framing_errors(self) -> int:
        return self._deframer.framing_errors

    def _send(self, arbitration_id: int, data: bytes) -> None:
        if len(data) > MAX_DATA:
            raise TransportError(f"{self.name}: expected at most {MAX_DATA} data bytes, but got {len(data)}")
        try:
            self.port.write(encode_frame(arbitration_id, data))
        except (serial.SerialException, OSError) as err:
            self._report("io_error", f"send 0x{arbitration_id:X}: {err}")
            raise TransportError(f"{self.name}: cannot send 0x{arbitration_id:X}: {err}") from err

    def _send_many(self, frames: list[tuple[int, bytes]]) -> None:
        for _, data in frames:
            if len(data) > MAX_DATA:
                raise TransportError(f"{self.name}: expected at most {MAX_DATA} data bytes, but got {len(data)}")
        try:
            # a chunk of telemetry (as fast as possible): enveloped at once; the compiled loop is numba's cached one
            # (the host's clients load it before START: drivers/link.py subscribe_block)
            if len(frames) >= BLOCK_MIN_FRAMES:
                self.port.write(blockcodec.enframe(frames))
            else:
                self.port.write(b"".join([encode_frame(i, d) for i, d in frames]))
        except (serial.SerialException, OSError) as err:
            self._report("io_error", f"send: {err}")
            raise TransportError(f"{self.name}: cannot send: {err}") from err

    def _send_blob(self, ids, blob, offsets) -> None:
        if len(ids) < BLOCK_MIN_FRAMES:
            return super()._send_blob(ids, blob, offsets)
        try:
            self.port.write(blockcodec.enframe_blob(ids, blob, offsets))  # data of at most 8 bytes: the codec's
        except (serial.SerialException, OSError) as err:
            self._report("io_error", f"send: {err}")
            raise TransportError(f"{self.name}: cannot send: {err}") from err

    def _recv_internal(self, timeout: float | None) -> Frame | None:
        if self._pending:
            return self._pending.popleft()
        try:
            waiting = self.port.in_waiting
            if waiting == 0 and timeout is not None and timeout <= 0:
                return None
            chunk = self.port.read(max(waiting, 1))
        except (serial.SerialException, OSError, TypeError) as err:
            if self._closed:
                return None
            self._report("io_error", str(err))
            time.sleep(_READ_TIMEOUT_S)
            return None
        if not chunk:
            return None
        now = time.time_ns()
        for arbitration_id, data in self._deframer.feed(chunk):
            self._pending.append(Frame(arbitration_id, data, now, True))
        for kind, detail in self._deframer.take_errors():
            self._report(kind, detail)
        return self._pending.popleft() if self._pending else None

    def unread(self) -> int | None:
        try:
            return len(self._pending) + self.port.in_waiting
        except (serial.SerialException, OSError, TypeError, AttributeError):  # closed, or vanished (a planned fault)
            return None

    def recv_many(self, timeout: float | None = None) -> list[Frame]:
        frame = self.recv(timeout)  # fills the pending queue from one read
        if frame is None:
            return []
        frames = [frame]
        frames += self._pending
        self._pending.clear()
        return frames

    def recv_block(self, timeout: float | None = None) -> FrameBlock | list[Frame]:
        """What one read brings, as a :class:`FrameBlock` if it is long (as a list of frames if it is short, and
        frames left from a ``recv`` first); at most ``timeout`` to wait for it; an empty list if nothing came."""
        if self._pending:
            frames = list(self._pending)
            self._pending.clear()
            return frames
        if self._closed:
            raise TransportError(f"{self.name}: recv on a closed transport")
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                waiting = self.port.in_waiting
                chunk = self.port.read(max(waiting, 1))
            except (serial.SerialException, OSError, TypeError) as err:
                if self._closed:
                    return []
                self._report("io_error", str(err))
                time.sleep(_READ_TIMEOUT_S)
                chunk = b""
            if chunk:
                now = time.time_ns()
                if len(chunk) < BLOCK_MIN_BYTES:  # a sample or two (real time): the frame path costs less
                    frames = [Frame(i, d, now, True) for i, d in self._deframer.feed(chunk)]
                    block = None
                else:
                    block = FrameBlock(*self._deframer.feed_block(chunk), now)
                for kind, detail in self._deframer.take_errors():
                    self._report(kind, detail)
                if block is None and frames:
                    return frames
                if block is not None and len(block.ids):
                    return block
            if self._closed or (deadline is not None and time.monotonic() >= deadline):
                return []

    def _shutdown(self) -> None:
        try:
            self.port.close()
        except (serial.SerialException, OSError):
            pass
