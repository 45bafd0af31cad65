"""``bench recover``: every intact record of a run's log, killed or damaged, copied into a complete,
indexed MCAP file that any MCAP reader opens; and, where the run's journal is beside it, what the
killed bench had queued and its writer had not yet written.

Messages are copied raw as they are read (bench/mcaplog.py's ``on_raw``), every one of them, also
those of channels that have no decoder here; memory stays flat however long the log. With a journal
(bench/journal.py), the log is copied up to the end its writer last noted, and the journal's records
from there are written as the writer would have written them (bench/mcapwriter.py's ``McapSink``), a
batch of them at a time.
"""

from __future__ import annotations

import itertools
from pathlib import Path

from mcap.writer import Writer

from . import batch, journal, mcaplog
from .mcapwriter import McapSink
from .outfiles import replacing

TAIL_RECORDS = 2000  # journal records a batch: memory stays flat however long the tail


def recover(src: str | Path, dst: str | Path) -> mcaplog.RunLog:
    """Copy every intact record of ``src`` into the new, complete MCAP file ``dst``, then the records of its
    journal that it lacks; returns what was read of ``src`` (``journal_records``: how many were added)."""
    src = Path(src)
    folder = journal.beside(src)
    progress = journal.progress(folder) if folder.is_dir() else None
    with replacing(dst, "-o") as out:  # whole or absent: a disk that fills leaves no half a copy
        sink = McapSink(None, "ema-bench recover", file=out)
        writer = sink.writer
        through, limit, controller = progress if progress is not None else (0, None, None)
        if controller:  # the run's message types, before the copy looks for its channels
            sink.write_batch(batch.batch([("controller", controller)], [], [], {}))
        copier = _Copier(writer, sink)
        log = mcaplog.read(src, topics=set(), on_raw=copier.message, limit=limit)
        if limit is not None and not log.error and not log.complete:
            log.error = f"byte {limit}, where its writer last noted a flush (the journal has what follows)"
        for name, data in log.metadata.items():
            writer.add_metadata(name, data)
        for a in log.attachments.values():
            writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        added = 0
        if progress is not None:
            records = journal.records(folder, through)
            while part := list(itertools.islice(records, TAIL_RECORDS)):
                sink.write_batch(batch.of_records(part))
                added += len(part)
        log.journal_records = added
        writer.add_metadata("recovery", {
            "source": str(src), "source_complete": str(log.complete), "source_truncated": str(log.truncated),
            "stopped_at": log.error or "end of file", "messages": str(copier.copied),
            "corruption": "; ".join(log.corruption) or "none",
            "journal": (f"{folder}: {added} records after the log's {through}" if progress is not None else
                        f"{folder}: its progress file is unreadable, not used" if folder.is_dir() else "none"),
        })
        sink.finish()
    return log


class _Copier:
    """Each channel of the source in the output: the sink's own for its topic and type, else registered (and
    its schema) the first time one of its messages comes."""

    def __init__(self, writer: Writer, sink: McapSink | None = None):
        self.writer = writer
        self.sink = sink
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
        schema = log.schemas.get(channel.schema_id) if channel is not None else None
        own = self.sink.channel_of(channel.topic, schema.name) if self.sink and schema else None
        if own is not None:
            out = own
        elif channel is None:  # its channel record was lost with a damaged chunk: keep the bytes all the same
            out = self.writer.register_channel(f"/unknown/channel_{channel_id}", "", 0)
        else:
            if schema is not None and channel.schema_id not in self.schema_ids:
                self.schema_ids[channel.schema_id] = self.writer.register_schema(schema.name, schema.encoding, schema.data)
            out = self.writer.register_channel(channel.topic, channel.message_encoding,
                                               self.schema_ids.get(channel.schema_id, 0), channel.metadata)
        self.channel_ids[channel_id] = out
        return out
