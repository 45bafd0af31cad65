"""The serial link's envelope: each frame is COBS-encoded and ends with a zero byte.

Inside the envelope: the 11-bit frame ID (2 bytes, little-endian), the 0-8 data bytes of the CAN
message of the same ID, and a CRC-16/CCITT-FALSE (``binascii.crc_hqx``, initial value 0xFFFF)
of those bytes, little-endian. The zero byte never occurs inside a COBS-encoded frame, so a
receiver that joins mid-stream, or meets garbage, resynchronises at the next zero.
"""

from __future__ import annotations

import binascii

from cobs import cobs

DELIMITER = b"\x00"
MAX_DATA = 8
CRC_INIT = 0xFFFF
_MAX_ENCODED = 2 + MAX_DATA + 2 + 2  # id, data, crc, and COBS's overhead byte (plus slack)


def crc16(payload: bytes) -> int:
    return binascii.crc_hqx(payload, CRC_INIT)


def encode_frame(arbitration_id: int, data: bytes) -> bytes:
    """One frame as it goes on the serial line, delimiter included."""
    body = arbitration_id.to_bytes(2, "little") + bytes(data)
    return cobs.encode(body + crc16(body).to_bytes(2, "little")) + DELIMITER


class Deframer:
    """Bytes in, (id, data) frames out; counts what it had to throw away."""

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.crc_errors = 0
        self.framing_errors = 0
        self.errors: list[tuple[str, str]] = []  # (kind, detail) since the last ``take_errors``

    def feed(self, chunk: bytes) -> list[tuple[int, bytes]]:
        self._buffer += chunk
        if DELIMITER not in chunk:
            if len(self._buffer) > 4 * _MAX_ENCODED:  # no delimiter for far too long: garbage
                self._error("framing_error", f"{len(self._buffer)} bytes without a delimiter")
                self._buffer.clear()
            return []
        *packets, rest = self._buffer.split(DELIMITER)
        self._buffer = bytearray(rest)
        frames = []
        decode, crc_of, append = cobs.decode, binascii.crc_hqx, frames.append
        for packet in packets:
            if not packet:
                continue  # back-to-back delimiters: an idle line or a resync marker
            try:  # the fast path: a whole, good frame
                body = decode(packet)
                if len(body) >= 4 and crc_of(body[:-2], CRC_INIT) == int.from_bytes(body[-2:], "little") \
                        and body[1] < 8 and len(packet) <= _MAX_ENCODED:
                    append((body[0] | body[1] << 8, body[2:-2]))
                    continue
            except cobs.DecodeError:
                pass
            self._unpack(bytes(packet))  # says what was wrong with it
        return frames

    def take_errors(self) -> list[tuple[str, str]]:
        errors, self.errors = self.errors, []
        return errors

    def _unpack(self, packet: bytes) -> tuple[int, bytes] | None:
        if len(packet) > _MAX_ENCODED:
            return self._error("framing_error", f"packet of {len(packet)} bytes is longer than any frame")
        try:
            body = cobs.decode(packet)
        except cobs.DecodeError as err:
            return self._error("framing_error", f"COBS: {err}")
        if len(body) < 4:
            return self._error("framing_error", f"packet of {len(body)} bytes is shorter than id + crc")
        payload, crc = body[:-2], int.from_bytes(body[-2:], "little")
        if crc16(payload) != crc:
            self.crc_errors += 1
            self.errors.append(("crc_error", f"crc 0x{crc:04X} != 0x{crc16(payload):04X}"))
            return None
        arbitration_id = int.from_bytes(payload[:2], "little")
        if arbitration_id > 0x7FF:
            return self._error("framing_error", f"frame ID 0x{arbitration_id:X} is not an 11-bit ID")
        return arbitration_id, payload[2:]

    def _error(self, kind: str, detail: str) -> None:
        self.framing_errors += 1
        self.errors.append((kind, detail))
        return None
