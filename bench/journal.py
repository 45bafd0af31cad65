"""The recorder's journal: every item the log is given, on disk the moment it is given, so a kill loses no more.

The log writer (bench/mcapwriter.py) takes items in batches and compresses them in chunks: batches and
chunks of half a second of device time cost half the CPU of small ones, but what a kill -9 of the bench
finds in the batch being built, the batch being written and the open chunk would be lost. So the
recorder (bench/recorder.py) also appends each item, as it queues it, to this journal: one ``write`` to
the page cache, which a killed process cannot take back.

- The bench appends records to segment files in the folder ``RUN.mcap.journal``; each batch says how many
  of the run's records it holds (``through``).
- The writer, after every chunk it flushes, notes in the folder's ``progress`` file how many records the
  file now holds and where it then ended. The bench deletes the segments the log holds in full, so the
  journal stays a few MiB however long the run.
- A bench killed alone: the writer writes the journal's tail, finishes the file and deletes the journal.
- Both killed: ``bench recover`` copies the log up to the noted end, and writes the journal's records from
  there (bench/mcaprecover.py).
- A closed, complete log: the bench deletes the journal.

Records: ``<u32 length><u32 crc32><u8 kind>`` and the payload: telemetry columns and frame blocks as raw
arrays (a read's few microseconds), single samples and frames packed by ``struct`` (a medium that reads a
frame at a time: python-can's), anything else pickled. Small records are gathered up to ``BUFFER_BYTES``
and written together, and at least at every batch (the sender's cycle, 20 ms of wall time at most): a kill
loses those few kilobytes at most. A record cut short by a kill ends the journal.
"""

from __future__ import annotations

import os
import pickle
import shutil
import struct
import zlib
from pathlib import Path

import numpy as np

from drivers.telemetry import EmaSample, LoadSample
from drivers.transport import Frame, FrameBlock

from .batch import sample_dtype

SEGMENT_BYTES = 4 * 2**20  # a segment is closed at a batch past this; the log's are deleted
BUFFER_BYTES = 4096  # small records gathered up to this before their write (a frame each: 73 bytes, 1.1 us a write)
SUFFIX = ".journal"
_SEGMENT_MAGIC = b"EMAJRN1\n"
_PROGRESS_MAGIC = b"EMAPRG1\n"
_RECORD = struct.Struct("<IIB")
_PROGRESS = struct.Struct("<8sQQ40s")  # magic, records the log holds, the log's bytes then, the controller
_COLUMNS = {1: ("ema", EmaSample._fields), 2: ("load", LoadSample._fields)}
_PICKLED, _BLOCK, _FRAME = 0, 3, 6
_BLOCK_HEAD = struct.Struct("<IqH")  # frames, host ns, the bus name's bytes
_FRAME_HEAD = struct.Struct("<qqqBBH")  # id, host ns, interface ns, is_rx, data bytes, the bus name's bytes
_ROWS = {4: ("ema", EmaSample), 5: ("load", LoadSample)}  # a sample alone, each field at its type (batch.INT_FIELDS)
_ROW = {kind: struct.Struct("<" + "".join("q" if sample_dtype(cls._fields)[f].kind == "i" else "d" for f in cls._fields))
        for kind, (_, cls) in _ROWS.items()}
_ROW_KIND = {cls: kind for kind, (_, cls) in _ROWS.items()}
_GATHERED = {*_ROWS, _FRAME}  # the small records, written a few kilobytes at a time
_KIND_AT = 8  # the kind's byte in a record


def beside(log_path: str | Path) -> Path:
    """The journal folder of the run log at ``log_path``."""
    log_path = Path(log_path)
    return log_path.with_name(log_path.name + SUFFIX)


def delete(directory: Path) -> None:
    """Delete a journal folder and all it holds (the log holds it all, or the run was refused)."""
    shutil.rmtree(directory, ignore_errors=True)


def remove_beside(log_path: str | Path) -> None:
    """Delete the journal of the run log at ``log_path``, if there is one."""
    delete(beside(log_path))


def _segment_name(first: int) -> str:
    return f"{first:012d}.seg"


class Journal:
    """The bench's end: appends, segment by segment. Not thread-safe: the recorder calls it under its lock."""

    def __init__(self, directory: Path, segment_bytes: int = SEGMENT_BYTES):
        self.directory = directory
        self.segment_bytes = segment_bytes
        if directory.exists():  # an earlier run's under the same log name: that log is being replaced too
            shutil.rmtree(directory)
        directory.mkdir()
        self.records = 0  # appended so far: the next one's number
        self._pending: list[bytes] = []  # small records not yet written (see flush)
        self._pending_bytes = 0
        self._segments: list[tuple[int, Path]] = []  # (first record, path), oldest first
        self._fd = -1
        self._bytes = 0
        try:
            with open(directory / "progress", "wb") as f:
                f.write(_PROGRESS.pack(_PROGRESS_MAGIC, 0, 0, b""))
            self._open()
        except OSError:  # a full disk: no journal left half made
            self.remove()
            raise

    def _open(self) -> None:
        path = self.directory / _segment_name(self.records)
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        self._segments.append((self.records, path))
        self._bytes = 0
        self._write(_SEGMENT_MAGIC)

    def _write(self, data: bytes) -> None:
        n = os.write(self._fd, data)
        if n != len(data):  # the disk took part of it: what follows would not be read back
            raise OSError(28, f"{os.strerror(28)} (the journal took {n} of {len(data)} bytes)")
        self._bytes += n

    def append(self, record: bytes) -> None:
        """One record (``encode``'s): on disk (the page cache) when this returns; a sample or a frame alone
        with the next few kilobytes' (``BUFFER_BYTES``), or at the next ``flush``."""
        self._pending.append(record)
        self._pending_bytes += len(record)
        self.records += 1
        if self._pending_bytes >= BUFFER_BYTES or record[_KIND_AT] not in _GATHERED:
            self.flush()

    def flush(self) -> None:
        """Write the records gathered so far (the sender calls it at every batch)."""
        if self._pending:
            data = b"".join(self._pending) if len(self._pending) > 1 else self._pending[0]
            self._pending.clear()
            self._pending_bytes = 0
            self._write(data)

    def rotate(self) -> None:
        """Start a new segment if this one is past its size (at a batch's boundary: the caller's)."""
        if self._bytes + self._pending_bytes >= self.segment_bytes:
            self.flush()
            os.close(self._fd)
            self._open()

    def release(self, through: int) -> None:
        """Delete the segments whose records the log holds in full (the writer's ``durable``)."""
        while len(self._segments) > 1 and self._segments[1][0] <= through:
            _, path = self._segments.pop(0)
            path.unlink(missing_ok=True)

    def close(self) -> None:
        """Write what is gathered, and close; a write that fails leaves the journal as it is."""
        if self._fd >= 0:
            try:
                self.flush()
            finally:
                os.close(self._fd)
                self._fd = -1

    def abandon(self) -> None:
        """Close without writing what is gathered (after a failed write: the disk takes no more)."""
        self._pending.clear()
        self._pending_bytes = 0
        self.close()

    def remove(self) -> None:
        self.abandon()
        delete(self.directory)


def encode(key, item) -> bytes:
    """A record of one queued item: ``key`` "ema", "load", "other" or ("frames", bus)."""
    kind = _ROW_KIND.get(type(item))
    if kind is not None:  # a sample alone (a medium read a frame at a time, or real time)
        try:
            payload = _ROW[kind].pack(*item)
        except struct.error:  # a field not of its type (a test's sample): pickled as it is
            kind, payload = _PICKLED, pickle.dumps((key, tuple(item)), protocol=pickle.HIGHEST_PROTOCOL)
        return _RECORD.pack(len(payload), zlib.crc32(payload), kind) + payload
    if type(item) is Frame:
        bus = key[1].encode()
        payload = _FRAME_HEAD.pack(item.arbitration_id, item.host_time_ns, item.interface_time_ns, item.is_rx,
                                   len(item.data), len(bus)) + bus + item.data
        return _RECORD.pack(len(payload), zlib.crc32(payload), _FRAME) + payload
    if type(item) is dict and key in ("ema", "load"):  # a read's samples as columns: raw arrays
        kind = 1 if key == "ema" else 2
        dtype = sample_dtype(_COLUMNS[kind][1])
        n = len(item["t_s"])
        payload = struct.pack("<I", n) + b"".join(
            np.ascontiguousarray(item[f], dtype.fields[f][0]).tobytes() for f in dtype.names)  # each an array of n
    elif isinstance(item, FrameBlock):
        kind, bus = _BLOCK, key[1].encode()
        payload = b"".join((_BLOCK_HEAD.pack(len(item.ids), int(item.host_time_ns), len(bus)), bus,
                            np.ascontiguousarray(item.ids, "<i8").tobytes(),
                            np.ascontiguousarray(item.data, np.uint8).tobytes(),
                            np.ascontiguousarray(item.lens, "<i8").tobytes()))
    else:
        kind = _PICKLED
        payload = pickle.dumps((key, tuple(item) if isinstance(item, tuple) else item), protocol=pickle.HIGHEST_PROTOCOL)
    return _RECORD.pack(len(payload), zlib.crc32(payload), kind) + payload


def _decode(kind: int, payload: bytes):
    if kind in _ROWS:
        return _ROWS[kind][0], _ROW[kind].unpack(payload)
    if kind == _FRAME:
        arbitration_id, t_ns, interface_ns, is_rx, n, k = _FRAME_HEAD.unpack_from(payload)
        at = _FRAME_HEAD.size
        bus = payload[at:at + k].decode()
        return ("frames", bus), Frame(arbitration_id, bytes(payload[at + k:at + k + n]), t_ns, bool(is_rx), interface_ns)
    if kind in _COLUMNS:
        key, fields = _COLUMNS[kind]
        (n,) = struct.unpack_from("<I", payload)
        dtype, at, columns = sample_dtype(fields), 4, {}
        for f in dtype.names:
            columns[f] = np.frombuffer(payload, dtype.fields[f][0], n, at)
            at += 8 * n
        return key, columns
    if kind == _BLOCK:
        n, t_ns, k = _BLOCK_HEAD.unpack_from(payload)
        at = _BLOCK_HEAD.size
        bus = payload[at:at + k].decode()
        at += k
        ids = np.frombuffer(payload, "<i8", n, at)
        data = np.frombuffer(payload, np.uint8, 8 * n, at + 8 * n).reshape(n, 8)
        lens = np.frombuffer(payload, "<i8", n, at + 16 * n)
        return ("frames", bus), FrameBlock(ids, data, lens, t_ns)
    key, item = pickle.loads(payload)
    return (tuple(key) if isinstance(key, list) else key), item


def records(directory: Path, start: int = 0):
    """``(key, item)`` of every whole record numbered ``start`` on, in order, up to the first one cut short
    or damaged (a kill in the middle of a write)."""
    segments = sorted((int(p.stem), p) for p in directory.glob("*.seg") if p.stem.isdigit())
    for i, (first, path) in enumerate(segments):
        if i + 1 < len(segments) and segments[i + 1][0] <= start:
            continue  # wholly before ``start``
        data = path.read_bytes()
        if not data.startswith(_SEGMENT_MAGIC):
            return
        at, number = len(_SEGMENT_MAGIC), first
        while at + _RECORD.size <= len(data):
            length, crc, kind = _RECORD.unpack_from(data, at)
            body = data[at + _RECORD.size:at + _RECORD.size + length]
            if len(body) != length or zlib.crc32(body) != crc:
                return
            at += _RECORD.size + length
            if number >= start:
                yield _decode(kind, body)
            number += 1
        if at != len(data) or (i + 1 < len(segments) and segments[i + 1][0] != number):
            return  # cut short, or a segment missing: nothing after it follows on


class Progress:
    """The writer's end: after each flushed chunk, how many records the log holds and where it then ended."""

    def __init__(self, directory: Path):
        self._fd = os.open(directory / "progress", os.O_WRONLY)

    def mark(self, through: int, offset: int, controller: str | None) -> None:
        os.pwrite(self._fd, _PROGRESS.pack(_PROGRESS_MAGIC, through, offset, (controller or "").encode()[:40]), 0)

    def close(self) -> None:
        os.close(self._fd)


def progress(directory: Path) -> tuple[int, int, str | None] | None:
    """(records the log holds, the log's bytes then, the run's controller), or None if unreadable."""
    try:
        data = (directory / "progress").read_bytes()
    except OSError:
        return None
    if len(data) < _PROGRESS.size:
        return None
    magic, through, offset, controller = _PROGRESS.unpack_from(data)
    if magic != _PROGRESS_MAGIC:
        return None
    return through, offset, controller.rstrip(b"\0").decode() or None
