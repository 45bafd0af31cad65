"""The compiled loops of drivers/blockcodec.py (numba), in a module of their own so that importing the
drivers does not import numba."""

from __future__ import annotations

import numpy as np
from numba import njit

_MAX_ENCODED = 2 + 8 + 2 + 2  # as drivers/framing.py: id, data, crc, COBS's overhead byte (plus slack)


def _crc_table() -> np.ndarray:
    table = np.zeros(256, np.int64)
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
        table[i] = crc & 0xFFFF
    return table


CRC_TABLE = _crc_table()  # CRC-16/CCITT-FALSE, as binascii.crc_hqx


@njit(cache=True)
def deframe(buf, body_length, ids, data, lens, pos):
    body = np.zeros(16, np.uint8)
    n = 0
    end = buf.size
    while pos < end:
        stop = pos
        while stop < end and buf[stop] != 0:
            stop += 1
        if stop >= end:
            break  # no delimiter: not a whole packet (the caller keeps it)
        size = stop - pos
        if size == 0:
            pos = stop + 1  # back-to-back delimiters
            continue
        if size > _MAX_ENCODED:
            return n, pos
        # COBS: each code byte says how far the next zero is; 0xFF (no zero) never occurs in a frame this short
        k, i = 0, pos
        while i < stop:
            code = np.int64(buf[i])
            if code == 0xFF or i + code > stop:
                return n, pos
            for j in range(i + 1, i + code):
                body[k] = buf[j]
                k += 1
            i += code
            if i < stop:
                body[k] = 0
                k += 1
        if k < 4 or body[1] >= 8:
            return n, pos
        frame_id = np.int64(body[0]) | (np.int64(body[1]) << 8)
        if body_length[frame_id] != k:
            return n, pos
        crc = np.int64(0xFFFF)
        for j in range(k - 2):
            crc = ((crc << 8) & 0xFFFF) ^ CRC_TABLE[((crc >> 8) ^ body[j]) & 0xFF]
        if crc != (np.int64(body[k - 2]) | (np.int64(body[k - 1]) << 8)):
            return n, pos
        ids[n] = frame_id
        lens[n] = k - 4
        for j in range(k - 4):
            data[n, j] = body[2 + j]
        n += 1
        pos = stop + 1
    return n, pos


@njit(cache=True)
def decode(ids, data, lens, length, count, start, bits, kind, scale, offset, scaled, values, ok):
    f32 = np.zeros(1, np.uint32)
    as_f32 = f32.view(np.float32)
    f64 = np.zeros(1, np.uint64)
    as_f64 = f64.view(np.float64)
    for i in range(ids.size):
        fid = ids[i]
        if count[fid] < 0 or lens[i] != length[fid]:
            continue
        v = np.uint64(0)
        for j in range(lens[i]):
            v |= np.uint64(data[i, j]) << np.uint64(8 * j)
        for k in range(count[fid]):
            field = v >> np.uint64(start[fid, k])
            nbits = bits[fid, k]
            if nbits < 64:
                field &= (np.uint64(1) << np.uint64(nbits)) - np.uint64(1)
            c = kind[fid, k]
            if c == 2:
                f32[0] = np.uint32(field)
                x = np.float64(as_f32[0])
            elif c == 3:
                f64[0] = field
                x = as_f64[0]
            elif c == 1:
                raw = np.int64(field)
                if field >> np.uint64(nbits - 1):
                    raw -= np.int64(1) << np.int64(nbits)
                x = np.float64(raw)
            else:
                x = np.float64(field)
            values[i, k] = x * scale[fid, k] + offset[fid, k] if scaled[fid, k] else x
        ok[i] = True


@njit(cache=True)
def enframe(ids, blob, offsets, out):
    """Each frame (``ids[i]``, ``blob[offsets[i]:offsets[i + 1]]``) as drivers/framing.py's encode_frame writes it,
    back to back into ``out``; returns the bytes written."""
    body = np.zeros(16, np.uint8)
    p = 0
    for i in range(ids.size):
        k = 2
        body[0], body[1] = ids[i] & 0xFF, (ids[i] >> 8) & 0xFF
        for j in range(offsets[i], offsets[i + 1]):
            body[k] = blob[j]
            k += 1
        crc = np.int64(0xFFFF)
        for j in range(k):
            crc = ((crc << 8) & 0xFFFF) ^ CRC_TABLE[((crc >> 8) ^ body[j]) & 0xFF]
        body[k], body[k + 1] = crc & 0xFF, crc >> 8
        k += 2
        # COBS: a code byte before each run of non-zero bytes, its length plus one (runs here are under 254)
        code_at, code = p, 1
        p += 1
        for j in range(k):
            if body[j] == 0:
                out[code_at] = code
                code_at, code = p, 1
                p += 1
            else:
                out[p] = body[j]
                p += 1
                code += 1
        out[code_at] = code
        out[p] = 0
        p += 1
    return p


@njit(cache=True)
def encode(ids, values, length, count, start, bits, kind, scale, offset, scaled, lo, hi, blob, offsets):
    """Frame ``i``'s data bytes from ``values[i, :count]``, as drivers/codec.py's generated encode writes them
    (``round`` half to even of ``(x - offset) / scale``, saturated at the raw range; a float's IEEE bits), into
    ``blob[offsets[i]:offsets[i + 1]]``. Returns the first frame it cannot encode as that encode would (a value
    that is not finite, or beyond a float32's range: the generated encode raises for it), else -1."""
    f32 = np.zeros(1, np.float32)
    f32_bits = f32.view(np.uint32)
    f64 = np.zeros(1, np.float64)
    f64_bits = f64.view(np.uint64)
    for i in range(ids.size):
        fid = ids[i]
        v = np.uint64(0)
        for k in range(count[fid]):
            x = values[i, k]
            nbits = bits[fid, k]
            mask = np.uint64(0xFFFFFFFFFFFFFFFF) if nbits >= 64 else (np.uint64(1) << np.uint64(nbits)) - np.uint64(1)
            if kind[fid, k] == 2:  # float32: struct's pack refuses a finite value that rounds to infinity
                f32[0] = x
                if np.isinf(f32[0]) and not np.isinf(x):
                    return i
                r = np.uint64(f32_bits[0])
            elif kind[fid, k] == 3:
                f64[0] = x
                r = f64_bits[0]
            else:
                y = (x - offset[fid, k]) / scale[fid, k] if scaled[fid, k] else x
                if not np.isfinite(y):
                    return i
                y = np.rint(y)  # Python's round(): half to even
                if y < lo[fid, k]:
                    y = lo[fid, k]
                elif y > hi[fid, k]:
                    y = hi[fid, k]
                r = np.uint64(np.int64(y))  # two's complement, as Python's & on a negative int
            v |= (r & mask) << np.uint64(start[fid, k])
        p = offsets[i]
        for j in range(length[fid]):
            blob[p + j] = np.uint8((v >> np.uint64(8 * j)) & np.uint64(0xFF))
    return -1


def warm() -> None:
    """Load the loops now, for the argument types the block path passes (a read's bytes and a send's data are
    read-only buffers: np.frombuffer), at the host's set-up and not under its first read of a run."""
    ids, data, lens = np.zeros(1, np.int64), np.zeros((1, 8), np.uint8), np.zeros(1, np.int64)
    deframe(np.frombuffer(b"\x00", np.uint8), np.zeros(0x800, np.int64), ids, data, lens, 0)
    enframe(ids, np.frombuffer(bytes(8), np.uint8), np.array([0, 8]), np.zeros(32, np.uint8))
    z, zf = np.zeros((0x800, 8), np.int64), np.zeros((0x800, 8))
    decode(ids, data, lens, np.zeros(0x800, np.int64), np.full(0x800, -1, np.int64), z, z, z, zf, zf,
           np.zeros((0x800, 8), np.bool_), np.zeros((1, 8)), np.zeros(1, np.bool_))
    encode(ids, np.zeros((1, 8)), np.zeros(0x800, np.int64), np.zeros(0x800, np.int64), z, z, z, zf, zf,
           np.zeros((0x800, 8), np.bool_), zf, zf, np.zeros(8, np.uint8), np.array([0, 8]))
