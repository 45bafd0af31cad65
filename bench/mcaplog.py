"""Reading a run's MCAP file back: whole, cut short by a killed writer, or damaged.

A file whose writer was killed has no summary and ends inside a record; the mcap package's default
reader recovers nothing from it. Here the file is walked record by record up to the first incomplete
one: everything before it is kept, from the header, metadata and attachments written in the first
second on. CRCs are checked where the file has them (chunks, attachments, the data section, the
summary): a damaged record is reported as corruption at its byte offset and skipped, and only a file
that ends inside a record is called truncated. Messages of topics a caller does not keep in memory
can be streamed to a handler (``bench inspect``) or copied raw (``bench recover``).

What is read goes into a :class:`bench.runlog.RunLog`; telemetry topics can be decoded a chunk at a
time straight into arrays (bench/pbcolumns.py), about five times faster than message by message.
"""

from __future__ import annotations

import gc
import mmap
import os
import struct
import zlib
from pathlib import Path

import numpy as np
import zstandard
from mcap.records import Attachment, Channel, Message, Schema
from mcap_protobuf.decoder import DecoderFactory

from .columns import TelemetryColumns
from .errors import BenchError
from .runlog import RunLog  # the run model this parser fills; callers name it mcaplog.RunLog too


MAGIC = b"\x89MCAP0\r\n"
KNOWN_OPCODES = set(range(0x01, 0x10))
RECORD_NAMES = {0x01: "header", 0x02: "footer", 0x03: "schema", 0x04: "channel", 0x05: "message", 0x06: "chunk",
                0x09: "attachment", 0x0C: "metadata", 0x0F: "data end"}  # 0x80-0xFF are user records, skipped; anything else is damage


_RELEASE_BYTES = 1 << 20  # the file's pages held at most, past the record being read


class _Stop(Exception):
    """The walk cannot go on (the file ends inside a record, or its record structure is broken)."""


def read(path: str | Path, keep_raw: bool = False, topics: set[str] | None = None, handlers=None,
         on_raw=None, columns: set[str] = frozenset(), blocks=None, until_data: bool = False,
         limit: int | None = None) -> RunLog:
    """Every intact record of the file; a truncated tail or a damaged record is reported in the RunLog
    (``truncated``, ``corruption``, ``error``), not raised.
    ``topics``: decode and keep only these (the others are still counted in ``skipped``).
    ``handlers``: topic -> ``handler(log_time, message)`` for topics decoded but not kept (streaming).
    ``on_raw(log, channel_id, sequence, log_time, publish_time, data)``: every message, decodable or not
    (``log``: this RunLog as read so far, with the channels and schemas seen).
    ``columns``: topics decoded a chunk at a time straight into arrays (``log.columns``, and
    ``log.telemetry``), not kept as messages; one whose schema bench/pbcolumns.py cannot read is
    kept as messages instead (``log.telemetry`` gives the same arrays either way).
    ``blocks``: topic -> ``deliver(columns)``: the topic's messages packed into blocks of columns (a few
    thousand rows, in the order logged) handed over and not kept: a pass over a long log in bounded
    memory (bench/runsummary.py). A block topic also in ``columns`` is decoded by the compiled walk
    (a chunk a block): five times faster, for numba's 150 MB or so.
    ``limit``: read the file's first ``limit`` bytes only (bench recover's copy up to the end a journal's
    progress noted, bench/journal.py); ``until_data``: stop at the first chunk: the header and what the recorder writes before the run (the
    run's description, its metadata and attachments), for the cost of those alone.

    The file is walked record by record over a memory map: chunks are decompressed and their
    records parsed here; indexes and the summary are skipped (they only repeat what the chunks hold).
    Except: with ``topics`` (and no ``keep_raw`` or ``on_raw``), a closed file whose summary's CRC holds
    names its channels up front, and a chunk whose message indexes show none of the topics read is
    not decompressed: its messages are counted from those indexes (``skipped``), and its bytes are
    still in the data section's CRC, so damage there is still found (as the data section's, not the
    chunk's). Indexing a run's events reads a few chunks, not all (bench/history.py).
    """
    path = Path(path)
    log = RunLog(path)
    try:
        f = open(path, "rb")
    except OSError as err:
        raise BenchError(f"cannot read '{path}': {err.strerror or err}") from err
    with f:
        size = os.fstat(f.fileno()).st_size
        if size < len(MAGIC) or f.read(len(MAGIC)) != MAGIC:
            raise BenchError(f"'{path}' is not an MCAP file (no MCAP magic at its start)")
        buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    blocks = blocks or {}
    if topics is not None:
        topics = set(topics) | set(columns) | set(blocks)
    state = _ChunkState(log, DecoderFactory(), topics, keep_raw, handlers or {}, on_raw, set(columns), blocks)
    state.until_data = until_data
    state.limit = limit
    state.skip_by_index = (topics is not None and not keep_raw and on_raw is None and limit is None
                          and _summary_channels(buf, state))
    collecting = gc.isenabled()
    gc.disable()  # a million decoded messages: the collector's passes over them would cost more than the read
    try:
        _walk(buf, state, log)
    except _Stop as err:
        log.error = str(err)
    finally:
        state.finish()
        buf.close()
        if collecting:
            gc.enable()
    if log.header is None:
        raise BenchError(f"'{path}' holds no MCAP records ({log.error or 'empty'}); is it an MCAP file?")
    return log


def _walk(buf, state: "_ChunkState", log: RunLog) -> None:
    view = memoryview(buf)
    try:
        _walk_records(buf, view, state, log)
    finally:
        view.release()  # the map cannot be closed while a view of it is held


def _walk_records(buf, view: memoryview, state: "_ChunkState", log: RunLog) -> None:
    end = len(buf)
    finished = end >= 2 * len(MAGIC) and buf[end - len(MAGIC):] == MAGIC  # the writer wrote its closing magic
    if state.limit is not None and state.limit < end:
        end, finished = state.limit, False
    off = len(MAGIC)
    header = _HEADER.unpack_from
    crc = zlib.crc32(view[:off])  # of the data section so far, for DataEnd: one pass as the walk goes
    released = 0
    while off < end:
        start = off
        if start - released >= _RELEASE_BYTES:  # pages read are let go: memory is not the file's length
            upto = start - start % mmap.PAGESIZE
            buf.madvise(mmap.MADV_DONTNEED, released, upto - released)
            released = upto
        if off + 9 > end:
            _cut(log, finished, f"the file ends inside a record header at byte {off}")
        op, length = header(buf, off)
        if op not in KNOWN_OPCODES and op < 0x80:
            log.corruption.append(f"unknown record opcode 0x{op:02X} at byte {start}")
            raise _Stop(f"corrupt at byte {start}: the record structure is broken")
        if op == 0x06 and state.until_data:
            return
        body, off = off + 9, off + 9 + length
        if off > end:
            _cut(log, finished, f"record 0x{op:02X} at byte {start} is cut short ({end - body} of {length} bytes)")
        state.data_crc, crc = crc, zlib.crc32(view[start:off], crc)
        try:
            if _record(buf, op, body, off, start, state, log):
                return
        except (struct.error, UnicodeDecodeError, ValueError, zstandard.ZstdError, IndexError) as err:
            log.corruption.append(f"{RECORD_NAMES.get(op, f'record 0x{op:02X}')} at byte {start}: "
                                  f"{type(err).__name__}: {err} (skipped)")


def _cut(log: RunLog, finished: bool, what: str):
    if finished:  # a closed file is whole: a record that runs past its end was damaged, not cut
        log.corruption.append(f"{what}, in a file that was closed")
        raise _Stop(f"corrupt: {what}")
    log.truncated = True
    raise _Stop(f"truncated: {what}")


def _record(buf, op: int, body: int, end: int, start: int, state: "_ChunkState", log: RunLog) -> bool:
    """One top-level record; True at the footer (the end)."""
    if op == 0x06:  # Chunk: start u64, end u64, uncompressed size u64, uncompressed CRC u32, compression, records
        t_start, t_end, uncompressed_size, crc = struct.unpack_from("<QQQI", buf, body)
        compression, pos = _string(buf, body + 28)
        (n,) = struct.unpack_from("<Q", buf, pos)
        if pos + 8 + n > end:
            raise ValueError(f"its records ({n} bytes) run past the record's end")
        counts = state.unwanted(buf, end) if state.skip_by_index else None
        if counts is not None:  # none of its channels is read: counted from its indexes, not decompressed
            for channel_id, count in counts.items():
                state.skipped[channel_id] = state.skipped.get(channel_id, 0) + count
        else:
            data = state.decompress(compression, buf[pos + 8:pos + 8 + n], uncompressed_size)
            if crc and zlib.crc32(data) != crc:
                log.corruption.append(f"chunk at byte {start}: CRC mismatch (its messages are skipped)")
                return False
            state.records(data)
        if log.time_range_ns is not None:
            t_start, t_end = min(t_start, log.time_range_ns[0]), max(t_end, log.time_range_ns[1])
        log.time_range_ns = (t_start, t_end)
    elif op == 0x05:  # a message outside chunks (not written by our recorder; not in the time range)
        state.records(buf[start:end])
    elif op == 0x03:
        state._schema(buf, body)
    elif op == 0x04:
        state._channel(buf, body)
    elif op == 0x01:  # Header: profile, library
        profile, pos = _string(buf, body)
        library, _ = _string(buf, pos)
        log.header = (profile, library)
    elif op == 0x0C:  # Metadata
        name, pos = _string(buf, body)
        log.metadata[name] = _map(buf, pos)
    elif op == 0x09:  # Attachment: log time, create time, name, media type, data, CRC of all before it
        log_time, create_time = struct.unpack_from("<QQ", buf, body)
        name, pos = _string(buf, body + 16)
        media_type, pos = _string(buf, pos)
        (n,) = struct.unpack_from("<Q", buf, pos)
        (crc,) = struct.unpack_from("<I", buf, pos + 8 + n)
        if crc and zlib.crc32(memoryview(buf)[body:pos + 8 + n]) != crc:
            log.corruption.append(f"attachment '{name}' at byte {start}: CRC mismatch (skipped)")
            return False
        log.attachments[name] = Attachment(create_time=create_time, log_time=log_time, name=name,
                                           media_type=media_type, data=bytes(buf[pos + 8:pos + 8 + n]))
    elif op == 0x0F:  # DataEnd: the CRC of everything before it; the summary that follows repeats what was read
        (crc,) = struct.unpack_from("<I", buf, body)
        if crc and state.data_crc != crc:
            log.corruption.append(f"data section (bytes 0 to {start}): CRC mismatch")
    elif op == 0x02:  # Footer: summary start, summary offset start, CRC of the summary and the footer's fields
        summary_start, _, crc = struct.unpack_from("<QQI", buf, body)
        if not _summary_holds(buf, summary_start or start, body, crc):
            log.corruption.append(f"summary (bytes {summary_start or start} to {end}): CRC mismatch")
        log.complete = True
        return True
    return False


def _summary_holds(buf, first: int, footer_body: int, crc: int) -> bool:
    """The Footer's CRC (0: none written) against the summary from ``first`` up to the Footer's CRC field."""
    return not crc or zlib.crc32(memoryview(buf)[first:footer_body + 16]) == crc


def _summary_channels(buf, state: "_ChunkState") -> bool:
    """Register the schemas and channels of a closed file's summary, if its CRC holds (False: no such summary)."""
    footer = len(buf) - len(MAGIC) - 9 - 20  # the Footer record: summary start, summary offset start, CRC
    if footer < len(MAGIC) or buf[len(buf) - len(MAGIC):] != MAGIC or buf[footer] != 0x02:
        return False
    try:
        summary_start, _, crc = struct.unpack_from("<QQI", buf, footer + 9)
        if not summary_start or not crc or not _summary_holds(buf, summary_start, footer + 9, crc):
            return False
        records, off = [], summary_start
        while off + 9 <= footer:
            op, length = _HEADER.unpack_from(buf, off)
            records.append((op, off + 9))
            off += 9 + length
        for wanted_op in (0x03, 0x04):  # schemas before the channels that name them
            for op, body in records:
                if op == wanted_op:
                    (state._schema if op == 0x03 else state._channel)(buf, body)
    except (struct.error, UnicodeDecodeError, ValueError, IndexError):
        return False
    return True


def _map(buf, pos: int) -> dict[str, str]:
    (n,) = struct.unpack_from("<I", buf, pos)
    out, p, stop = {}, pos + 4, pos + 4 + n
    while p < stop:
        k, p = _string(buf, p)
        v, p = _string(buf, p)
        out[k] = v
    return out


_HEADER = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")


class _ChunkState:
    """Parses the records inside chunks directly: the mcap package's generic record reader costs
    about 20 µs a message, this loop about 1 µs (a 10-minute run holds 1.2 million messages)."""

    def __init__(self, log: RunLog, factory, topics, keep_raw: bool, handlers: dict, on_raw,
                 columns: set[str] = frozenset(), blocks: dict | None = None):
        self.log, self.factory, self.topics, self.keep_raw = log, factory, topics, keep_raw
        self.blocks = blocks or {}
        # a block topic the compiled walk cannot take goes message by message, packed into blocks
        self.handlers = {**{t: _Blocks(deliver) for t, deliver in self.blocks.items()}, **handlers}
        self.on_raw = on_raw
        self.wanted: dict[int, tuple] = {}  # channel id -> (topic, decode, deliver) for channels to decode
        self.skipped: dict[int, int] = {}  # channel id -> messages not decoded
        self.zstd = zstandard.ZstdDecompressor()
        # columns need the compiled walk, which sees no single message: not with keep_raw or on_raw
        self.columns = columns if not keep_raw and on_raw is None else frozenset()
        self.gathers: dict[int, tuple] = {}  # channel id -> (topic, pbcolumns.Gather)
        self.data_crc = 0  # CRC of the file before the current record
        self.skip_by_index = False  # a chunk none of whose channels is read is counted from its indexes (read())

    def unwanted(self, buf, pos: int) -> dict[int, int] | None:
        """Messages per channel of the chunk that ends at ``pos``, from the message index records after it, if
        none of those channels is read; else (or if the chunk has no such indexes) None."""
        counts, size = {}, len(buf)
        while pos + 9 + 6 <= size:
            op, length = _HEADER.unpack_from(buf, pos)
            if op != 0x07 or pos + 9 + length > size:
                break
            channel_id, n = struct.unpack_from("<HI", buf, pos + 9)  # then (log time, offset) pairs, 16 bytes each
            counts[channel_id] = counts.get(channel_id, 0) + n // 16
            pos += 9 + length
        if not counts or any(c in self.wanted or c in self.gathers or c not in self.log.channels for c in counts):
            return None
        return counts

    def decompress(self, compression: str, data, uncompressed_size: int) -> bytes:
        if compression == "zstd":
            return self.zstd.decompress(data, max_output_size=uncompressed_size)
        if compression == "":
            return bytes(data)
        if compression == "lz4":
            import lz4.frame

            return lz4.frame.decompress(data)
        raise ValueError(f"unknown chunk compression '{compression}'")

    def records(self, buf: bytes) -> None:
        if self.columns:
            return self._records_compiled(buf)
        wanted, skipped = self.wanted, self.skipped
        header = _HEADER.unpack_from
        unpack_msg = _MESSAGE.unpack_from
        keep_raw, on_raw = self.keep_raw, self.on_raw
        off, end = 0, len(buf)
        while off + 9 <= end:
            op, length = header(buf, off)
            body = off + 9
            off = body + length
            if off > end:
                raise ValueError(f"a record inside the chunk runs {off - end} bytes past its end")
            if op == 0x05:  # Message: channel u16, sequence u32, log time u64, publish time u64, data
                channel_id = buf[body] | buf[body + 1] << 8
                if on_raw is not None:  # every message, whether it can be decoded or not
                    _, sequence, log_time, publish_time = unpack_msg(buf, body)
                    on_raw(self.log, channel_id, sequence, log_time, publish_time, buf[body + 22:off])
                target = wanted.get(channel_id)
                if target is None:
                    skipped[channel_id] = skipped.get(channel_id, 0) + 1
                    continue
                _, sequence, log_time, publish_time = unpack_msg(buf, body)
                data = buf[body + 22:off]
                target[2]((log_time, target[1](data)))
                if keep_raw:
                    self.log.raw.append(Message(channel_id=channel_id, sequence=sequence, log_time=log_time,
                                                publish_time=publish_time, data=bytes(data)))
            elif op == 0x03:
                self._schema(buf, body)
            elif op == 0x04:
                self._channel(buf, body)

    def _records_compiled(self, buf: bytes) -> None:
        """The chunk's records indexed by a compiled walk; the column topics' messages decoded into
        arrays there, the other wanted messages one by one as :meth:`records` does, in their order."""
        from . import pbcolumns

        data = np.frombuffer(buf, np.uint8)
        ops, starts, ends, channels, stop = pbcolumns.index_records(data)
        for i in np.flatnonzero((ops == 0x03) | (ops == 0x04)):  # every chunk repeats what its messages use
            (self._schema if ops[i] == 0x03 else self._channel)(buf, int(starts[i]) + 9)
        is_message = ops == 0x05
        ids, m_starts, m_ends = channels[is_message], starts[is_message], ends[is_message]
        one_by_one = np.zeros(ids.size, np.bool_)
        for channel_id in np.unique(ids).tolist():
            mine = ids == channel_id
            if channel_id in self.gathers:
                self.gathers[channel_id][1].add(data, m_starts[mine], m_ends[mine])
            elif channel_id in self.wanted:
                one_by_one |= mine
            else:
                self.skipped[channel_id] = self.skipped.get(channel_id, 0) + int(np.count_nonzero(mine))
        unpack_msg = _MESSAGE.unpack_from
        for i in np.flatnonzero(one_by_one).tolist():
            body, end = int(m_starts[i]) + 9, int(m_ends[i])
            target = self.wanted[int(ids[i])]
            _, _, log_time, _ = unpack_msg(buf, body)
            target[2]((log_time, target[1](buf[body + 22:end])))
        if stop != len(buf) and len(buf) - stop >= 9:
            raise ValueError(f"a record inside the chunk runs past its end (at byte {stop} of {len(buf)})")

    def finish(self) -> None:
        for topic, gather in self.gathers.values():
            if topic in self.blocks:  # a pbcolumns.Stream: its rows were handed on
                self.log.streamed[topic] += gather.rows
            else:
                self.log.columns[topic] = gather.columns()
        for handler in self.handlers.values():
            if isinstance(handler, _Blocks):
                handler.flush()
        for channel_id, n in self.skipped.items():
            channel = self.log.channels.get(channel_id)
            if channel is not None:
                self.log.skipped[channel.topic] += n

    def _schema(self, buf: bytes, pos: int) -> None:
        (sid,) = struct.unpack_from("<H", buf, pos)
        name, pos = _string(buf, pos + 2)
        encoding, pos = _string(buf, pos)
        (n,) = struct.unpack_from("<I", buf, pos)
        self.log.schemas[sid] = Schema(id=sid, name=name, encoding=encoding, data=bytes(buf[pos + 4:pos + 4 + n]))

    def _channel(self, buf: bytes, pos: int) -> None:
        cid, schema_id = struct.unpack_from("<HH", buf, pos)
        topic, pos = _string(buf, pos + 4)
        encoding, pos = _string(buf, pos)
        meta = _map(buf, pos)
        channel = Channel(id=cid, schema_id=schema_id, topic=topic, message_encoding=encoding, metadata=meta)
        self.register(channel)

    def register(self, channel: Channel) -> None:
        self.log.channels[channel.id] = channel
        topic = channel.topic
        handler = self.handlers.get(topic)
        if channel.id in self.wanted or channel.id in self.gathers or (
                handler is None and self.topics is not None and topic not in self.topics):
            return  # known already (every chunk repeats its channels), or not wanted
        schema = self.log.schemas.get(channel.schema_id)
        compiled = handler is None or topic in self.blocks
        if topic in self.columns and compiled and channel.message_encoding == "protobuf" and schema is not None:
            from . import pbcolumns

            lay = pbcolumns.layout(schema.name, schema.data)
            if lay is not None:
                self.gathers[channel.id] = (topic, pbcolumns.Stream(lay, self.blocks[topic]) if topic in self.blocks
                                            else pbcolumns.Gather(lay))
                return
        decode = self.factory.decoder_for(channel.message_encoding, self.log.schemas.get(channel.schema_id))
        if decode is None:
            return
        if handler is None:
            deliver = self.log.messages[topic].append
        else:
            streamed = self.log.streamed

            def deliver(item, handler=handler, topic=topic):
                streamed[topic] += 1
                handler(*item)
        self.wanted[channel.id] = (topic, decode, deliver)


class _Blocks:
    """``handler(log_time, message)`` that hands the messages on as blocks of columns (bench/columns.py)."""

    def __init__(self, deliver):
        self.deliver = deliver
        self._rows = TelemetryColumns()
        self._n = 0

    def __call__(self, log_time: int, message) -> None:
        self._rows(log_time, message)
        self._n += 1
        if self._n >= TelemetryColumns.BLOCK:
            self.flush()

    def flush(self) -> None:
        if self._n:
            block, self._rows, self._n = self._rows.columns(), TelemetryColumns(), 0
            self.deliver(block)


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    return bytes(buf[pos + 4:pos + 4 + n]).decode(), pos + 4 + n
