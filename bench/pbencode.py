"""A batch of telemetry samples turned into MCAP message records at once, compiled: the log writer's hot path.

Building a protobuf message per sample, serialising it and handing it to the mcap package's
``Writer.add_message`` (seven small writes, an index entry and the statistics, all in Python) cost
the writer process about 15 µs a sample. Here one compiled loop writes a whole batch's records of
one channel, each message in protobuf's wire format as ``SerializeToString`` writes it for these
flat proto3 messages (fields in number order; a field at its default, 0 or +0.0, left out; int64
as ten-byte two's complement), so the file is the same byte for byte (tests/test_pbencode.py holds
it to protobuf's own). The inverse is bench/pbcolumns.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers import aot
from profiles.jit import njit

DOUBLE, VARINT = 1, 0  # protobuf wire types this encoder writes
_DOUBLE_TYPES = {1}  # FieldDescriptor.TYPE_DOUBLE
_VARINT_TYPES = {3, 4, 13}  # int64, uint64, uint32
RECORD_HEADER = 9 + 22  # opcode, record length; channel, sequence, log time, publish time
_MAX_FIELD = 2 + 10  # a tag of up to two bytes and a ten-byte varint


@dataclass(frozen=True)
class Layout:
    """How a flat message type is written: per field in number order its tag's bytes, wire type, and
    the row's column it takes (into the float64 array for doubles, the int64 array for integers)."""

    names: tuple[str, ...]
    tags: np.ndarray  # (fields, 2) uint8: the tag's varint bytes
    tag_len: np.ndarray  # (fields,) 1 or 2
    wire: np.ndarray  # DOUBLE or VARINT
    column: np.ndarray  # index into the float or the int columns
    floats: tuple[str, ...]
    ints: tuple[str, ...]


def layout(cls) -> Layout:
    """The layout of a generated protobuf class whose fields are doubles and integers, numbered below 2048."""
    fields = sorted(cls.DESCRIPTOR.fields, key=lambda f: f.number)
    bad = [f.name for f in fields if f.type not in _DOUBLE_TYPES | _VARINT_TYPES or f.number >= 2048
           or f.is_repeated or f.has_presence]  # presence: a zero would be written
    if bad:
        raise ValueError(f"{cls.DESCRIPTOR.full_name}: fields {bad} are not flat doubles or integers")
    floats = tuple(f.name for f in fields if f.type in _DOUBLE_TYPES)
    ints = tuple(f.name for f in fields if f.type in _VARINT_TYPES)
    n = len(fields)
    tags, tag_len = np.zeros((n, 2), np.uint8), np.zeros(n, np.int64)
    wire, column = np.zeros(n, np.int64), np.zeros(n, np.int64)
    for k, f in enumerate(fields):
        wire[k] = DOUBLE if f.type in _DOUBLE_TYPES else VARINT
        tag = f.number << 3 | int(wire[k])
        if tag < 0x80:
            tags[k, 0], tag_len[k] = tag, 1
        else:
            tags[k] = (tag & 0x7F) | 0x80, tag >> 7
            tag_len[k] = 2
        column[k] = floats.index(f.name) if f.type in _DOUBLE_TYPES else ints.index(f.name)
    return Layout(tuple(f.name for f in fields), tags, tag_len, wire, column, floats, ints)


def records(lay: Layout, floats: np.ndarray, ints: np.ndarray, channel_id: int, log_times: np.ndarray,
            publish_times: np.ndarray) -> tuple[bytes, np.ndarray]:
    """The MCAP Message records of a batch (rows of ``floats`` and ``ints`` in the layout's columns), back
    to back, and where each starts in them."""
    n = floats.shape[0]
    out = np.empty(n * (RECORD_HEADER + _MAX_FIELD * len(lay.names)), np.uint8)
    starts = np.empty(n, np.int64)
    size = _kernel()(np.ascontiguousarray(floats, np.float64), np.ascontiguousarray(ints, np.int64), lay.tags,
                    lay.tag_len, lay.wire, lay.column, channel_id, np.ascontiguousarray(log_times, np.int64),
                    np.ascontiguousarray(publish_times, np.int64), out, starts)
    return out[:size].tobytes(), starts


# The loop ahead of time (drivers/aot.py), so that the bench's set-up needs no numba.
KERNELS = aot.KernelSet("pbencode", home=__name__, module=__name__, functions=("_records",), warm="warm",
                        sources=("bench/pbencode.py",))


def _kernel():
    return KERNELS.choose("_records", _records)


def warm() -> None:
    """Load the compiled loop now (from its build, or numba's cache: tens of ms), not at the first batch of a run;
    while a build runs (drivers/aot.py), the call goes through numba and gives the build its argument types."""
    lay = Layout(("x",), np.zeros((1, 2), np.uint8), np.ones(1, np.int64), np.ones(1, np.int64), np.zeros(1, np.int64),
                 ("x",), ())
    records(lay, np.zeros((1, 1)), np.zeros((1, 0), np.int64), 1, np.zeros(1, np.int64), np.zeros(1, np.int64))


@njit(cache=True)
def _records(floats, ints, tags, tag_len, wire, column, channel_id, log_times, publish_times, out, starts):
    bits = np.empty(1, np.float64)
    as_u64 = bits.view(np.uint64)
    p = 0
    for m in range(floats.shape[0]):
        start = p
        starts[m] = start
        out[p] = 0x05  # Message
        p += 9  # the record's length, once known
        out[p] = channel_id & 0xFF
        out[p + 1] = (channel_id >> 8) & 0xFF
        for k in range(4):
            out[p + 2 + k] = 0  # sequence
        _put_u64(out, p + 6, np.uint64(log_times[m]))
        _put_u64(out, p + 14, np.uint64(publish_times[m]))
        p += 22
        for f in range(wire.size):
            if wire[f] == 1:
                bits[0] = floats[m, column[f]]
                value = as_u64[0]
                if value == 0:  # +0.0 is proto3's default, left out; -0.0 is not
                    continue
                p = _put_tag(out, p, tags, tag_len, f)
                _put_u64(out, p, value)
                p += 8
            else:
                value = np.uint64(ints[m, column[f]])  # two's complement: a negative int64 is ten bytes
                if value == 0:
                    continue
                p = _put_tag(out, p, tags, tag_len, f)
                while value >= 0x80:
                    out[p] = np.uint8((value & np.uint64(0x7F)) | np.uint64(0x80))
                    value >>= np.uint64(7)
                    p += 1
                out[p] = np.uint8(value)
                p += 1
        _put_u64(out, start + 1, np.uint64(p - start - 9))
    return p


@njit(cache=True, inline="always")
def _put_tag(out, p, tags, tag_len, f):
    for k in range(tag_len[f]):
        out[p + k] = tags[f, k]
    return p + tag_len[f]


@njit(cache=True, inline="always")
def _put_u64(out, p, value):
    for k in range(8):
        out[p + k] = np.uint8((value >> np.uint64(8 * k)) & np.uint64(0xFF))
