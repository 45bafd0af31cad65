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
from mcap.exceptions import McapError
import struct

import zstandard
from mcap.records import Attachment, Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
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
        msgs = [m for _, m in self.messages.get(topic, [])]
        if not msgs:
            return {}
        names = [f.name for f in msgs[0].DESCRIPTOR.fields]
        data = {n: np.array([getattr(m, n) for m in msgs]) for n in names}
        order = np.argsort(data["sample_counter"], kind="stable")
        return {n: v[order] for n, v in data.items()}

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
        times = [t for msgs in self.messages.values() for t, _ in msgs[:1]] + [t for msgs in self.messages.values() for t, _ in msgs[-1:]]
        return (max(times) - min(times)) / 1e9 if times else 0.0


def read(path: str | Path, keep_raw: bool = False, topics: set[str] | None = None) -> RunLog:
    """Every complete record of the file; a truncated tail is reported in ``error``, not raised.
    ``topics``: decode only these (the others are still counted in ``skipped``)."""
    path = Path(path)
    log = RunLog(path)
    decoders = {}
    factory = DecoderFactory()
    try:
        stream = open(path, "rb")
    except OSError as err:
        raise BenchError(f"cannot read '{path}': {err.strerror or err}") from err
    state = _ChunkState(log, decoders, factory, topics, keep_raw)
    with stream:
        try:
            for record in StreamReader(stream, emit_chunks=True, record_size_limit=2**31).records:
                if isinstance(record, Chunk):
                    state.chunk(record)
                elif isinstance(record, Schema):
                    log.schemas[record.id] = record
                elif isinstance(record, Channel):
                    state.register(record)
                elif isinstance(record, Message):
                    channel = log.channels.get(record.channel_id)
                    decode = decoders.get(record.channel_id)
                    if channel is None or decode is None:
                        continue
                    if topics is not None and channel.topic not in topics:
                        log.skipped[channel.topic] += 1
                        continue
                    log.messages[channel.topic].append((record.log_time, decode(record.data)))
                    if keep_raw:
                        log.raw.append(record)
                elif isinstance(record, Metadata):
                    log.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Attachment):
                    log.attachments[record.name] = record
                elif isinstance(record, Footer):
                    log.complete = True
        except (McapError, EOFError, ValueError, OSError) as err:
            log.error = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
        except Exception as err:  # a chunk cut mid-way fails in the decompressor: keep what came before
            log.error = f"{type(err).__name__}: {err}"
    if not log.schemas and not log.messages:
        raise BenchError(f"'{path}' holds no MCAP records ({log.error or 'empty'}); is it an MCAP file?")
    return log


class _ChunkState:
    """Parses the records inside chunks directly: the mcap package's generic record reader costs
    about 20 µs a message, this loop about 1 µs (a 10-minute run holds 1.2 million messages)."""

    def __init__(self, log: RunLog, decoders: dict, factory, topics, keep_raw: bool):
        self.log, self.decoders, self.factory, self.topics, self.keep_raw = log, decoders, factory, topics, keep_raw
        self.wanted: dict[int, tuple] = {}  # channel id -> (topic, decode, list) for channels to decode
        self.zstd = zstandard.ZstdDecompressor()

    def chunk(self, chunk: Chunk) -> None:
        if chunk.compression == "zstd":
            buf = self.zstd.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "":
            buf = chunk.data
        else:
            import lz4.frame

            buf = lz4.frame.decompress(chunk.data)
        log, wanted, skipped = self.log, self.wanted, self.log.skipped
        unpack_msg = struct.Struct("<HIQQ").unpack_from
        off, end = 0, len(buf)
        while off + 9 <= end:
            op = buf[off]
            length = int.from_bytes(buf[off + 1:off + 9], "little")
            body = off + 9
            off = body + length
            if op == 0x05:  # Message
                channel_id, sequence, log_time, publish_time = unpack_msg(buf, body)
                target = wanted.get(channel_id)
                if target is None:
                    channel = log.channels.get(channel_id)
                    if channel is not None:
                        skipped[channel.topic] += 1
                    continue
                data = buf[body + 22:off]
                target[2].append((log_time, target[1](data)))
                if self.keep_raw:
                    log.raw.append(Message(channel_id=channel_id, sequence=sequence, log_time=log_time,
                                           publish_time=publish_time, data=bytes(data)))
            elif op == 0x03:
                self._schema(buf, body)
            elif op == 0x04:
                self._channel(buf, body)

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
        (n,) = struct.unpack_from("<I", buf, pos)
        meta, p, stop = {}, pos + 4, pos + 4 + n
        while p < stop:
            k, p = _string(buf, p)
            v, p = _string(buf, p)
            meta[k] = v
        channel = Channel(id=cid, schema_id=schema_id, topic=topic, message_encoding=encoding, metadata=meta)
        self.register(channel)

    def register(self, channel: Channel) -> None:
        self.log.channels[channel.id] = channel
        if self.topics is None or channel.topic in self.topics:
            decode = self.factory.decoder_for(channel.message_encoding, self.log.schemas.get(channel.schema_id))
            self.decoders[channel.id] = decode
            if decode is not None:
                self.wanted[channel.id] = (channel.topic, decode, self.log.messages[channel.topic])


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    return bytes(buf[pos + 4:pos + 4 + n]).decode(), pos + 4 + n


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
