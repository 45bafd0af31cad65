"""Reading a run's MCAP file back, whole or cut short by a killed writer, and recovering the latter.

A file whose writer was killed has no summary and ends inside a record; the mcap package's default
reader recovers nothing from it. Here the file is read as a stream of records (``StreamReader``),
chunk by chunk, until the first incomplete record: everything before it is kept.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import gc
import mmap
import operator
import os
import struct

import zstandard
from mcap.records import Attachment, Channel, Message, Schema
from mcap.writer import CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory

from .errors import BenchError


@dataclass
class RunLog:
    path: Path
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: dict[str, list] = field(default_factory=lambda: defaultdict(list))  # topic -> [(log_time, decoded)]
    raw: list[Message] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, Attachment] = field(default_factory=dict)
    skipped: Counter = field(default_factory=Counter)
    complete: bool = False  # the footer was reached: the writer closed the file
    error: str = ""  # why reading stopped early, for a cut-short file

    @property
    def counts(self) -> Counter:
        return Counter({topic: len(msgs) for topic, msgs in self.messages.items()}) + self.skipped

    def telemetry(self, topic: str = "/ema/telemetry") -> dict[str, np.ndarray]:
        """Channel-major arrays of a telemetry topic, in sample order."""
        msgs = self.messages.get(topic, [])
        if not msgs:
            return {}
        names = [f.name for f in msgs[0][1].DESCRIPTOR.fields]
        ints = [n for n in names if n in ("sample_counter", "host_time_ns")]  # exact: host ns exceed 2**53
        floats = [n for n in names if n not in ints]
        get_f, get_i = operator.attrgetter(*floats), operator.attrgetter(*ints)
        frows = np.array([get_f(m) for _, m in msgs], dtype=float)  # one C call per message for all fields
        irows = np.array([get_i(m) for _, m in msgs], dtype=np.int64).reshape(len(msgs), len(ints))
        order = np.argsort(irows[:, ints.index("sample_counter")], kind="stable")
        if not np.all(order == np.arange(order.size)):
            frows, irows = frows[order], irows[order]
        data = {n: frows[:, i] for i, n in enumerate(floats)}
        data.update({n: irows[:, i] for i, n in enumerate(ints)})
        return {n: data[n] for n in names}

    def frames(self):
        """Every raw frame: (bus, is_rx, arbitration_id, data, host_time_ns), in the order logged."""
        for _, batch in self.messages.get("/frames", []):
            for is_rx, fid, data, t in zip(batch.is_rx, batch.arbitration_id, batch.data, batch.host_time_ns):
                yield batch.bus, is_rx, fid, data, t

    def events(self) -> list:
        return [m for _, m in self.messages.get("/events", [])]

    @property
    def end_cause(self) -> str | None:
        ends = [e for e in self.events() if e.kind == "end"]
        return ends[-1].detail if ends else None

    @property
    def duration_s(self) -> float:
        times = [t for msgs in self.messages.values() if msgs for t in (msgs[0][0], msgs[-1][0])]
        return (max(times) - min(times)) / 1e9 if times else 0.0


MAGIC = b"\x89MCAP0\r\n"


def read(path: str | Path, keep_raw: bool = False, topics: set[str] | None = None) -> RunLog:
    """Every complete record of the file; a truncated tail is reported in ``error``, not raised.
    ``topics``: decode only these (the others are still counted in ``skipped``).

    The file is walked record by record over a memory map: chunks are decompressed and their
    records parsed here; indexes and the summary are skipped (they only repeat what the chunks hold).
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
    state = _ChunkState(log, DecoderFactory(), topics, keep_raw)
    collecting = gc.isenabled()
    gc.disable()  # a million decoded messages: the collector's passes over them would cost more than the read
    try:
        _walk(buf, state, log)
    except Exception as err:  # a record cut mid-way (a killed writer): keep everything before it
        log.error = f"{type(err).__name__}: {err}"
    finally:
        state.finish()
        buf.close()
        if collecting:
            gc.enable()
    if not log.schemas and not log.messages:
        raise BenchError(f"'{path}' holds no MCAP records ({log.error or 'empty'}); is it an MCAP file?")
    return log


def _walk(buf, state: "_ChunkState", log: RunLog) -> None:
    off, end = len(MAGIC), len(buf)
    header = _HEADER.unpack_from
    while off < end:
        if off + 9 > end:
            log.error = f"truncated record header at byte {off}"
            return
        op, length = header(buf, off)
        body, off = off + 9, off + 9 + length
        if off > end:
            log.error = f"record 0x{op:02X} at byte {body - 9} is cut short ({end - body} of {length} bytes)"
            return
        if op == 0x06:  # Chunk
            _, _, uncompressed_size, _ = struct.unpack_from("<QQQI", buf, body)
            compression, pos = _string(buf, body + 28)
            (n,) = struct.unpack_from("<Q", buf, pos)
            state.chunk(compression, buf[pos + 8:pos + 8 + n], uncompressed_size)
        elif op == 0x05:
            state.records(buf[body - 9:off])
        elif op == 0x03:
            state._schema(buf, body)
        elif op == 0x04:
            state._channel(buf, body)
        elif op == 0x0C:  # Metadata
            name, pos = _string(buf, body)
            log.metadata[name] = _map(buf, pos)
        elif op == 0x09:  # Attachment
            log_time, create_time = struct.unpack_from("<QQ", buf, body)
            name, pos = _string(buf, body + 16)
            media_type, pos = _string(buf, pos)
            (n,) = struct.unpack_from("<Q", buf, pos)
            log.attachments[name] = Attachment(create_time=create_time, log_time=log_time, name=name,
                                               media_type=media_type, data=bytes(buf[pos + 8:pos + 8 + n]))
        elif op == 0x0F:  # DataEnd: the summary that follows repeats what was read
            pass
        elif op == 0x02:  # Footer
            log.complete = True
            return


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

    def __init__(self, log: RunLog, factory, topics, keep_raw: bool):
        self.log, self.factory, self.topics, self.keep_raw = log, factory, topics, keep_raw
        self.wanted: dict[int, tuple] = {}  # channel id -> (topic, decode, list) for channels to decode
        self.skipped: dict[int, int] = {}  # channel id -> messages not decoded
        self.zstd = zstandard.ZstdDecompressor()

    def chunk(self, compression: str, data: bytes, uncompressed_size: int) -> None:
        if compression == "zstd":
            buf = self.zstd.decompress(data, max_output_size=uncompressed_size)
        elif compression == "":
            buf = bytes(data)
        elif compression == "lz4":
            import lz4.frame

            buf = lz4.frame.decompress(data)
        else:
            raise ValueError(f"unknown chunk compression '{compression}'")
        self.records(buf)

    def records(self, buf: bytes) -> None:
        wanted, skipped = self.wanted, self.skipped
        header = _HEADER.unpack_from
        unpack_msg = _MESSAGE.unpack_from
        keep_raw = self.keep_raw
        off, end = 0, len(buf)
        while off + 9 <= end:
            op, length = header(buf, off)
            body = off + 9
            off = body + length
            if op == 0x05:  # Message: channel u16, sequence u32, log time u64, publish time u64, data
                channel_id = buf[body] | buf[body + 1] << 8
                target = wanted.get(channel_id)
                if target is None:
                    skipped[channel_id] = skipped.get(channel_id, 0) + 1
                    continue
                _, sequence, log_time, publish_time = unpack_msg(buf, body)
                data = buf[body + 22:off]
                target[2].append((log_time, target[1](data)))
                if keep_raw:
                    self.log.raw.append(Message(channel_id=channel_id, sequence=sequence, log_time=log_time,
                                                publish_time=publish_time, data=bytes(data)))
            elif op == 0x03:
                self._schema(buf, body)
            elif op == 0x04:
                self._channel(buf, body)

    def finish(self) -> None:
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
        if self.topics is None or channel.topic in self.topics:
            decode = self.factory.decoder_for(channel.message_encoding, self.log.schemas.get(channel.schema_id))
            if decode is not None:
                self.wanted[channel.id] = (channel.topic, decode, self.log.messages[channel.topic])


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    return bytes(buf[pos + 4:pos + 4 + n]).decode(), pos + 4 + n


def _topic_columns(path: str, topic: str) -> dict[str, np.ndarray]:
    return read(path, topics={topic}).telemetry(topic)


def telemetry_columns(path: str | Path, topics: list[str], while_reading=None) -> dict[str, dict[str, np.ndarray]]:
    """Several telemetry topics as arrays, each read by a process of its own (one core each: a
    10-minute run's two topics take about 4.5 s apiece, most of it protobuf decoding).
    ``while_reading()`` runs in this process meanwhile; its result is returned under ``None``."""
    import concurrent.futures
    import multiprocessing

    path = str(path)
    with concurrent.futures.ProcessPoolExecutor(max_workers=len(topics),
                                                mp_context=multiprocessing.get_context("fork")) as pool:
        futures = {t: pool.submit(_topic_columns, path, t) for t in topics}
        extra = while_reading() if while_reading is not None else None
        out = {t: f.result() for t, f in futures.items()}
    out[None] = extra
    return out


def recover(src: str | Path, dst: str | Path) -> RunLog:
    """Copy every complete record of ``src`` into a new, complete MCAP file ``dst``."""
    log = read(src, keep_raw=True)
    with open(dst, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile="ema-bench", library="ema-bench recover")
        schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in log.schemas.items()}
        channel_ids = {cid: writer.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), c.metadata)
                       for cid, c in log.channels.items()}
        for m in log.raw:
            writer.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        for name, data in log.metadata.items():
            writer.add_metadata(name, data)
        for a in log.attachments.values():
            writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        writer.add_metadata("recovery", {"source": str(src), "source_complete": str(log.complete),
                                         "stopped_at": log.error or "end of file"})
        writer.finish()
    return log
