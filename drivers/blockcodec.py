"""What one read of a serial line brings, deframed and decoded at once, compiled: the host's telemetry path.

As fast as possible a read brings about 150 frames. Through drivers/framing.py and drivers/codec.py each
costs a COBS decode, a CRC, a ``Frame`` and a generated decode in Python, about 10 µs. Here two compiled
loops do the same for a whole read: :func:`deframe` (the envelope's fast path, the same checks as
``Deframer.feed``'s; a packet that fails them is handed back to that slow path, which says what was wrong),
and :func:`decode` (every signal of every frame, ``raw * scale + offset`` as the generated decode computes it,
bit for bit: tests/test_blockcodec.py). The sending side's: :func:`encode` (every frame's data bytes from its
signals, as the generated encode writes them, for the virtual devices' telemetry chunks) and :func:`enframe`
(a chunk of frames in the envelope at once). The loops come from their ahead-of-time build (drivers/aot.py),
or from numba, imported on first use and not with the drivers.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import aot

MAX_SIGNALS = 8
_KINDS = {"unsigned": 0, "signed": 1, "f32": 2, "f64": 3}
_kernels = None


class Tables(NamedTuple):
    """A codec's messages by frame ID: data length, signal count (-1: not decoded here), each signal's layout."""

    length: np.ndarray  # (2048,)
    count: np.ndarray
    start: np.ndarray  # (2048, MAX_SIGNALS)
    bits: np.ndarray
    kind: np.ndarray
    scale: np.ndarray
    offset: np.ndarray
    scaled: np.ndarray  # bool: raw * scale + offset (else the raw value, as the generated decode has it)
    lo: np.ndarray  # each integer signal's raw range (float64: under 2**53), where the encode saturates
    hi: np.ndarray


def tables(codec) -> Tables:
    shape = (0x800, MAX_SIGNALS)
    t = Tables(np.zeros(0x800, np.int64), np.full(0x800, -1, np.int64), np.zeros(shape, np.int64), np.zeros(shape, np.int64),
               np.zeros(shape, np.int64), np.ones(shape), np.zeros(shape), np.zeros(shape, np.bool_), np.zeros(shape),
               np.zeros(shape))
    for m in codec.messages:
        # an integer over 52 bits does not fit a float64 column exactly: such a message stays with the generated code
        if not 0 <= m.frame_id < 0x800 or len(m.signals) > MAX_SIGNALS or any(
                s.length > 52 and not s.is_float for s in m.signals):
            continue
        t.length[m.frame_id], t.count[m.frame_id] = m.length, len(m.signals)
        for k, s in enumerate(m.signals):
            kind = ("f32" if s.length == 32 else "f64") if s.is_float else ("signed" if s.signed else "unsigned")
            t.start[m.frame_id, k], t.bits[m.frame_id, k], t.kind[m.frame_id, k] = s.start, s.length, _KINDS[kind]
            t.scale[m.frame_id, k], t.offset[m.frame_id, k] = s.scale, s.offset
            t.scaled[m.frame_id, k] = not (s.is_float or s.is_integer)
            if not s.is_float:
                t.lo[m.frame_id, k], t.hi[m.frame_id, k] = s.raw_range
    return t


# The loops ahead of time (drivers/aot.py), so that the host's set-up needs no numba.
KERNELS = aot.KernelSet("block", home=__name__, module="drivers._blockkernels",
                        functions=("deframe", "enframe", "decode", "encode"), warm="warm", sources=("drivers/_blockkernels.py",))


def kernels():
    """The compiled loops: from their build when there is a fresh one, else numba's (compiled once, then
    from its cache)."""
    global _kernels
    if _kernels is None:
        built = KERNELS.load()
        if built is None:
            from . import _blockkernels

            _blockkernels.warm()
            built = _blockkernels
        _kernels = built
    return _kernels


def deframe(buf: np.ndarray, body_length: np.ndarray, ids: np.ndarray, data: np.ndarray, lens: np.ndarray,
            pos: int) -> tuple[int, int]:
    """Packets of ``buf`` (whole, each ending in a zero) from ``pos``: the good ones into ``ids``, ``data``,
    ``lens``; returns (frames, where it stopped): the end, or the start of a packet the fast path refused."""
    return kernels().deframe(buf, body_length, ids, data, lens, pos)


def enframe(frames: list[tuple[int, bytes]]) -> bytes:
    """Frames (id, data of at most 8 bytes) in the serial envelope, back to back, as encode_frame writes each."""
    datas = [d for _, d in frames]
    offsets = np.zeros(len(frames) + 1, np.int64)
    np.cumsum([len(d) for d in datas], out=offsets[1:])
    out = np.empty(len(frames) * 16, np.uint8)
    size = kernels().enframe(np.array([i for i, _ in frames], np.int64), np.frombuffer(b"".join(datas), np.uint8),
                             offsets, out)
    return out[:size].tobytes()


def encode(t: Tables, ids: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Frames ``ids`` (int64, each a message of ``t``) from their signals' ``values`` (rows, in the message's
    signal order): (their data bytes back to back, where each starts and ends, the first frame that only the
    generated encode can say what is wrong with, or -1), the bytes equal to the generated encode's."""
    offsets = np.zeros(ids.size + 1, np.int64)
    np.cumsum(t.length[ids], out=offsets[1:])
    blob = np.zeros(offsets[-1], np.uint8)
    bad = kernels().encode(ids, np.ascontiguousarray(values, np.float64), t.length, t.count, t.start, t.bits, t.kind,
                           t.scale, t.offset, t.scaled, t.lo, t.hi, blob, offsets)
    return blob, offsets, int(bad)


def enframe_blob(ids: np.ndarray, blob: np.ndarray, offsets: np.ndarray) -> bytes:
    """Frames (``ids[i]``, ``blob[offsets[i]:offsets[i + 1]]``) in the serial envelope, back to back."""
    out = np.empty(ids.size * 16, np.uint8)
    return out[:kernels().enframe(ids, blob, offsets, out)].tobytes()


def decode(t: Tables, ids: np.ndarray, data: np.ndarray, lens: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every frame's signals (rows, in the message's signal order) and whether it was decoded here."""
    values = np.zeros((ids.size, MAX_SIGNALS))
    ok = np.zeros(ids.size, np.bool_)
    kernels().decode(ids, data, lens, t.length, t.count, t.start, t.bits, t.kind, t.scale, t.offset, t.scaled,
                     values, ok)
    return values, ok
