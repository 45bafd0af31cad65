"""``bench recover``: every intact record of a run's log, killed or damaged, copied into a complete,
indexed MCAP file that any MCAP reader opens.

Messages are copied raw as they are read (bench/mcaplog.py's ``on_raw``), every one of them, also
those of channels that have no decoder here; memory stays flat however long the log.
"""

from __future__ import annotations

from pathlib import Path

from mcap.writer import CompressionType, Writer

from . import mcaplog
from .outfiles import replacing


def recover(src: str | Path, dst: str | Path) -> mcaplog.RunLog:
    """Copy every intact record of ``src`` into the new, complete MCAP file ``dst``; returns what was read."""
    with replacing(dst, "-o") as out:  # whole or absent: a disk that fills leaves no half a copy
        writer = Writer(out, compression=CompressionType.ZSTD, enable_data_crcs=True)
        writer.start(profile="ema-bench", library="ema-bench recover")
        copier = _Copier(writer)
        log = mcaplog.read(src, topics=set(), on_raw=copier.message)
        for name, data in log.metadata.items():
            writer.add_metadata(name, data)
        for a in log.attachments.values():
            writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        writer.add_metadata("recovery", {
            "source": str(src), "source_complete": str(log.complete), "source_truncated": str(log.truncated),
            "stopped_at": log.error or "end of file", "messages": str(copier.copied),
            "corruption": "; ".join(log.corruption) or "none",
        })
        writer.finish()
    return log


class _Copier:
    """Registers each channel (and its schema) in the output the first time one of its messages comes."""

    def __init__(self, writer: Writer):
        self.writer = writer
        self.schema_ids: dict[int, int] = {}
        self.channel_ids: dict[int, int] = {}
        self.copied = 0

    def message(self, log: mcaplog.RunLog, channel_id: int, sequence: int, log_time: int, publish_time: int,
                data) -> None:
        out = self.channel_ids.get(channel_id)
        if out is None:
            out = self._register(log, channel_id)
        self.writer.add_message(out, log_time, bytes(data), publish_time, sequence)
        self.copied += 1

    def _register(self, log: mcaplog.RunLog, channel_id: int) -> int:
        channel = log.channels.get(channel_id)
        if channel is None:  # its channel record was lost with a damaged chunk: keep the bytes all the same
            out = self.writer.register_channel(f"/unknown/channel_{channel_id}", "", 0)
        else:
            schema = log.schemas.get(channel.schema_id)
            if schema is not None and channel.schema_id not in self.schema_ids:
                self.schema_ids[channel.schema_id] = self.writer.register_schema(schema.name, schema.encoding, schema.data)
            out = self.writer.register_channel(channel.topic, channel.message_encoding,
                                               self.schema_ids.get(channel.schema_id, 0), channel.metadata)
        self.channel_ids[channel_id] = out
        return out
