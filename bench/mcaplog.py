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
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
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
    with stream:
        try:
            for record in StreamReader(stream, record_size_limit=2**31).records:
                if isinstance(record, Schema):
                    log.schemas[record.id] = record
                elif isinstance(record, Channel):
                    log.channels[record.id] = record
                    schema = log.schemas.get(record.schema_id)
                    decoders[record.id] = factory.decoder_for(record.message_encoding, schema)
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
