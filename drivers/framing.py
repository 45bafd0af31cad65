"""The serial link's envelope: each frame is COBS-encoded and ends with a zero byte.

Inside the envelope: the 11-bit frame ID (2 bytes, little-endian), the 0-8 data bytes of the CAN
message of the same ID, and a CRC-16/CCITT-FALSE (``binascii.crc_hqx``, initial value 0xFFFF)
of those bytes, little-endian. The zero byte never occurs inside a COBS-encoded frame, so a
receiver that joins mid-stream, or meets garbage, resynchronises at the next zero. A receiver
passes on only frames whose ID and length the message catalogue defines: a packet that is not
one of them is a framing error, even when its CRC holds.
"""

from __future__ import annotations

import binascii
import collections
from collections.abc import Mapping

from cobs import cobs

from . import catalogue

DELIMITER = b"\x00"
MAX_DATA = 8
CRC_INIT = 0xFFFF
_MAX_ENCODED = 2 + MAX_DATA + 2 + 2  # id, data, crc, and COBS's overhead byte (plus slack)
MAX_ERROR_RECORDS = 256  # kept between two ``take_errors``; every error is counted, however many


def crc16(payload: bytes) -> int:
    return binascii.crc_hqx(payload, CRC_INIT)


def encode_frame(arbitration_id: int, data: bytes) -> bytes:
    """One frame as it goes on the serial line, delimiter included."""
    body = arbitration_id.to_bytes(2, "little") + bytes(data)
    return cobs.encode(body + crc16(body).to_bytes(2, "little")) + DELIMITER


class Deframer:
    """Bytes in, (id, data) frames out; counts what it had to throw away.

    ``lengths``: frame ID -> data length of every frame to accept (default: the message catalogue's).
    """

    def __init__(self, lengths: Mapping[int, int] | None = None) -> None:
        self._buffer = bytearray()
        self._lengths = catalogue.frame_lengths() if lengths is None else dict(lengths)
        # the fast path's check: a list indexed by the 11-bit ID holding id + data + crc bytes (0: unknown)
        self._body_length = [0] * 0x800
        for frame_id, n in self._lengths.items():
            if 0 <= frame_id < 0x800:
                self._body_length[frame_id] = n + 4
        self._body_array = None  # the same as an array, for the compiled path (feed_block)
        self.crc_errors = 0
        self.framing_errors = 0
        # (kind, detail) since the last ``take_errors``: the latest MAX_ERROR_RECORDS (the counts hold all)
        self.errors: collections.deque[tuple[str, str]] = collections.deque(maxlen=MAX_ERROR_RECORDS)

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
        decode, crc_of, append, body_length = cobs.decode, binascii.crc_hqx, frames.append, self._body_length
        for packet in packets:
            if not packet:
                continue  # back-to-back delimiters: an idle line or a resync marker
            try:  # the fast path: a whole, good frame of an ID and length the catalogue defines
                body = decode(packet)
                if len(packet) <= _MAX_ENCODED and len(body) >= 4 and body[1] < 8 \
                        and body_length[body[0] | body[1] << 8] == len(body) \
                        and crc_of(body[:-2], CRC_INIT) == int.from_bytes(body[-2:], "little"):
                    append((body[0] | body[1] << 8, body[2:-2]))
                    continue
            except cobs.DecodeError:
                pass
            frame = self._unpack(bytes(packet))  # says what was wrong with it
            if frame is not None:  # the slow path's checks are the fast path's: not reached, but never lost
                append(frame)
        return frames

    def feed_block(self, chunk: bytes):
        """As :meth:`feed`, the frames as arrays: IDs, data (rows of 8 bytes), data lengths (drivers/blockcodec.py)."""
        import numpy as np

        from . import blockcodec

        self._buffer += chunk
        last = self._buffer.rfind(DELIMITER)
        if last < 0:
            self.feed(b"")  # the same check of a buffer with no delimiter for far too long
            last = -1
        whole = bytes(self._buffer[:last + 1])
        del self._buffer[:last + 1]
        cap = whole.count(DELIMITER)
        ids, data, lens = np.empty(cap, np.int64), np.zeros((cap, MAX_DATA), np.uint8), np.empty(cap, np.int64)
        if self._body_array is None:
            self._body_array = np.array(self._body_length, np.int64)
        buf = np.frombuffer(whole, np.uint8)
        n = pos = 0
        while pos < len(whole):
            got, pos = blockcodec.deframe(buf, self._body_array, ids[n:], data[n:], lens[n:], pos)
            n += got
            if pos >= len(whole):
                break
            stop = whole.index(DELIMITER, pos)  # a packet the fast path refused: the slow path says why
            frame = self._unpack(whole[pos:stop])
            if frame is not None:
                ids[n], lens[n] = frame[0], len(frame[1])
                data[n, :len(frame[1])] = np.frombuffer(frame[1], np.uint8)
                n += 1
            pos = stop + 1
        return ids[:n], data[:n], lens[:n]

    def take_errors(self) -> list[tuple[str, str]]:
        errors = list(self.errors)
        self.errors.clear()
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
        expected = self._lengths.get(arbitration_id)
        if expected is None:
            return self._error("framing_error", f"frame ID 0x{arbitration_id:X} is not in the message catalogue")
        if expected != len(payload) - 2:
            return self._error("framing_error", f"frame 0x{arbitration_id:X} with {len(payload) - 2} data bytes;"
                                                f" the catalogue defines {expected}")
        return arbitration_id, payload[2:]

    def _error(self, kind: str, detail: str) -> None:
        self.framing_errors += 1
        self.errors.append((kind, detail))
        return None
