"""A run's log as read back (bench/mcaplog.py fills it): records, decoded messages, and the views
the tools need (telemetry as arrays, raw frames, events), with what was damaged or missing."""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.records import Attachment, Channel, Message, Schema

from .columns import TelemetryColumns  # INT_FIELDS: one list, for pbcolumns too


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
    streamed: Counter = field(default_factory=Counter)  # topic -> messages handed to a handler, not kept
    header: tuple[str, str] | None = None  # (profile, library) of the Header record
    time_range_ns: tuple[int, int] | None = None  # first and last message log time, from the chunks read
    complete: bool = False  # the footer was reached: the writer closed the file
    truncated: bool = False  # the file ends inside a record (a killed writer)
    error: str = ""  # why reading stopped early
    corruption: list[str] = field(default_factory=list)  # damaged records, each with its byte offset
    columns: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # topic -> arrays, read as columns
    journal_records: int = 0  # bench recover: records of the run's journal written after the log's own

    @property
    def counts(self) -> Counter:
        gathered = Counter({topic: len(next(iter(c.values()), ())) for topic, c in self.columns.items()})
        return Counter({topic: len(msgs) for topic, msgs in self.messages.items()}) + self.skipped + self.streamed + gathered

    def telemetry(self, topic: str = "/ema/telemetry") -> dict[str, np.ndarray]:
        """Channel-major arrays of a telemetry topic, in sample order (from the compiled walk where it ran)."""
        if topic in self.columns:
            return self.columns[topic]
        columns = TelemetryColumns()  # bench/columns.py: 8 bytes a field a sample, not a message each
        for log_time, message in self.messages.get(topic, []):
            columns(log_time, message)
        return columns.columns()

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
        """From the first to the last message of any topic (the chunks' time ranges)."""
        if self.time_range_ns is None:
            return 0.0
        return (self.time_range_ns[1] - self.time_range_ns[0]) / 1e9
