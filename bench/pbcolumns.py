"""A chunk's protobuf messages of one channel decoded straight into column arrays, compiled.

Decoding a telemetry message through protobuf's Python API and gathering its fields costs about
7 µs; a 10-minute run holds 1.2 million. Here a compiled loop walks the chunk's records and parses
the messages' wire format itself into one float64 and one int64 array, field by field as the log's
own schema numbers them (so a log written with other fields decodes too). Only flat messages of
scalar fields qualify (doubles, floats, varint integers and bools): a schema with anything else is
left to the message path (bench/mcaplog.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from profiles.jit import njit

from .columns import INT_FIELDS

# the field kinds this decoder reads, by protobuf's FieldDescriptor type number
DOUBLE, FLOAT, VARINT = 1, 2, 3
_KIND_OF_TYPE = {1: DOUBLE, 2: FLOAT, 3: VARINT, 4: VARINT, 5: VARINT, 8: VARINT, 13: VARINT}  # int64 uint64 int32 bool uint32
_WIRE_OF_KIND = {DOUBLE: 1, FLOAT: 5, VARINT: 0}


@dataclass(frozen=True)
class Layout:
    """Where each field of a message type goes: ``slot[number]`` its column (-1: none), ``kind[number]``
    how it is read, ``to_int[number]`` whether its column is in the int64 array."""

    names: tuple[str, ...]  # every field, in the schema's order
    floats: tuple[str, ...]
    ints: tuple[str, ...]
    slot: np.ndarray
    kind: np.ndarray
    to_int: np.ndarray


def layout(schema_name: str, schema_data: bytes) -> Layout | None:
    """The layout of ``schema_name`` in a protobuf FileDescriptorSet, or None if it does not qualify."""
    from google.protobuf import descriptor_pb2

    try:
        files = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    except Exception:  # not a descriptor set: the message path will say what it makes of it
        return None
    for file in files.file:
        for message in file.message_type:
            if f"{file.package}.{message.name}".lstrip(".") == schema_name:
                return _layout(message)
    return None


def _layout(message) -> Layout | None:
    fields = list(message.field)
    if not fields or any(f.label == f.LABEL_REPEATED or f.type not in _KIND_OF_TYPE or f.number > 1000 for f in fields):
        return None
    names = tuple(f.name for f in fields)
    ints = tuple(n for n in names if n in INT_FIELDS)
    floats = tuple(n for n in names if n not in INT_FIELDS)
    size = max(f.number for f in fields) + 1
    slot, kind, to_int = np.full(size, -1, np.int64), np.zeros(size, np.int64), np.zeros(size, np.bool_)
    for f in fields:
        kind[f.number] = _KIND_OF_TYPE[f.type]
        to_int[f.number] = f.name in INT_FIELDS
        slot[f.number] = ints.index(f.name) if f.name in INT_FIELDS else floats.index(f.name)
    return Layout(names, floats, ints, slot, kind, to_int)


@njit(cache=True)
def index_records(data):
    """Every whole record of a chunk's records: (opcode, start, end, channel id or -1) arrays and the
    offset where the walk stopped (the length of ``data`` unless a record runs past it)."""
    n = data.size
    count, off = 0, 0
    while off + 9 <= n:
        length = _u64(data, off + 1)
        if length < 0 or length > n - off - 9:
            break
        count += 1
        off += 9 + length
    ops = np.empty(count, np.uint8)
    starts = np.empty(count, np.int64)
    ends = np.empty(count, np.int64)
    channels = np.full(count, -1, np.int64)
    off = 0
    for i in range(count):
        length = _u64(data, off + 1)
        ops[i], starts[i], ends[i] = data[off], off, off + 9 + length
        if data[off] == 0x05 and length >= 22:
            channels[i] = data[off + 9] | (np.int64(data[off + 10]) << 8)
        off += 9 + length
    return ops, starts, ends, channels, off


@njit(cache=True)
def decode(data, starts, ends, slot, kind, to_int, out_f, out_i):
    """The messages (records from ``starts`` to ``ends``) into rows of ``out_f`` and ``out_i``, which
    hold zeros (a field left out of a message is zero in proto3). Returns -1, or the index of the first
    message that is not well formed."""
    bits = np.empty(1, np.uint64)
    as_double = bits.view(np.float64)
    word = np.empty(1, np.uint32)
    as_float = word.view(np.float32)
    for m in range(starts.size):
        p, end = starts[m] + 9 + 22, ends[m]  # the record's header, then channel, sequence, log and publish time
        while p < end:
            tag, p = _varint(data, p, end)
            if p < 0:
                return m
            number, wire = np.int64(tag >> np.uint64(3)), np.int64(tag & np.uint64(7))
            known = number < slot.size and slot[number] >= 0
            if known and wire != _wire(kind[number]):
                return m
            if wire == 0:
                value, p = _varint(data, p, end)
                if p < 0:
                    return m
                if known:
                    if to_int[number]:
                        out_i[m, slot[number]] = np.int64(value)  # two's complement: negative int64 round-trips
                    else:
                        out_f[m, slot[number]] = np.float64(np.int64(value))
            elif wire == 1:
                if p + 8 > end:
                    return m
                if known:
                    bits[0] = _u64u(data, p)
                    if to_int[number]:
                        return m  # a double into an integer column: not a schema this decoder reads
                    out_f[m, slot[number]] = as_double[0]
                p += 8
            elif wire == 5:
                if p + 4 > end:
                    return m
                if known:
                    word[0] = np.uint32(_u64u4(data, p))
                    out_f[m, slot[number]] = np.float64(as_float[0])
                p += 4
            elif wire == 2:
                length, p = _varint(data, p, end)
                if p < 0 or np.int64(length) > end - p:
                    return m
                p += np.int64(length)
            else:
                return m
    return -1


@njit(cache=True, inline="always")
def _wire(k):
    return 1 if k == 1 else (5 if k == 2 else 0)


@njit(cache=True, inline="always")
def _u64(data, off):
    v = np.int64(0)
    for k in range(7, -1, -1):
        v = (v << 8) | np.int64(data[off + k])
    return v


@njit(cache=True, inline="always")
def _u64u(data, off):
    v = np.uint64(0)
    for k in range(7, -1, -1):
        v = (v << np.uint64(8)) | np.uint64(data[off + k])
    return v


@njit(cache=True, inline="always")
def _u64u4(data, off):
    v = np.uint64(0)
    for k in range(3, -1, -1):
        v = (v << np.uint64(8)) | np.uint64(data[off + k])
    return v


@njit(cache=True, inline="always")
def _varint(data, p, end):
    """(value, next position), or position -1 if the varint runs past ``end`` or beyond 10 bytes."""
    value = np.uint64(0)
    shift = np.uint64(0)
    for _ in range(10):
        if p >= end:
            return value, -1
        b = data[p]
        p += 1
        value |= np.uint64(b & 0x7F) << shift
        if b < 0x80:
            return value, p
        shift += np.uint64(7)
    return value, -1


class Gather:
    """One channel's columns, a chunk at a time; :meth:`columns` gives the arrays as
    ``RunLog.telemetry`` does (field -> array, in sample-counter order)."""

    def __init__(self, lay: Layout):
        self.layout = lay
        self._f: list[np.ndarray] = []
        self._i: list[np.ndarray] = []
        self.rows = 0

    def add(self, data: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> None:
        out_f, out_i = self._decode(data, starts, ends)
        self._f.append(out_f)
        self._i.append(out_i)
        self.rows += starts.size

    def _decode(self, data: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lay = self.layout
        out_f = np.zeros((starts.size, len(lay.floats)))
        out_i = np.zeros((starts.size, len(lay.ints)), np.int64)
        bad = decode(data, starts, ends, lay.slot, lay.kind, lay.to_int, out_f, out_i)
        if bad >= 0:
            raise ValueError(f"message at byte {int(starts[bad])} of the chunk is not well formed protobuf")
        return out_f, out_i

    def _named(self, floats: np.ndarray, ints: np.ndarray) -> dict[str, np.ndarray]:
        lay = self.layout
        data = {n: floats[:, k] for k, n in enumerate(lay.floats)}
        data.update({n: ints[:, k] for k, n in enumerate(lay.ints)})
        return {n: data[n] for n in lay.names}

    def columns(self) -> dict[str, np.ndarray]:
        lay = self.layout
        if not self.rows:
            return {}
        floats = np.concatenate(self._f) if len(self._f) != 1 else self._f[0]
        ints = np.concatenate(self._i) if len(self._i) != 1 else self._i[0]
        self._f, self._i = [], []
        if "sample_counter" in lay.ints:
            order = np.argsort(ints[:, lay.ints.index("sample_counter")], kind="stable")
            if np.any(order != np.arange(order.size)):
                floats, ints = floats[order], ints[order]
        return self._named(floats, ints)


class Stream(Gather):
    """Gather's decoding with nothing kept: each chunk's columns (in the order logged) are handed to
    ``deliver(columns)`` as they are decoded; ``rows`` counts them."""

    def __init__(self, lay: Layout, deliver):
        super().__init__(lay)
        self.deliver = deliver

    def add(self, data: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> None:
        out_f, out_i = self._decode(data, starts, ends)
        self.rows += starts.size
        self.deliver(self._named(out_f, out_i))

    def columns(self) -> dict[str, np.ndarray]:
        return {}
