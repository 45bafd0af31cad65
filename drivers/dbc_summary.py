"""What the wire needs of the DBC, as plain data, and its copy in ``__pycache__`` beside the file.

cantools parses the DBC (strictly: overlapping signals are an error) and nothing else does: the summary
is taken from its database, and saved as JSON under a name that carries the DBC's SHA-256 and which
cantools made it, so that an edit of the file or an upgrade rebuilds it. A process that finds it (every one after
the first) reads it in a millisecond instead of importing cantools and parsing. The objects answer to the
attribute names of cantools' own messages and signals that drivers/codec.py and drivers/catalogue.py use.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

FORMAT = 1  # of the JSON below: a change of its shape is a new number


@dataclass(frozen=True)
class Signal:
    name: str
    start: int
    length: int
    byte_order: str
    is_signed: bool
    scale: float
    offset: float
    is_float: bool
    unit: str | None
    choices: dict[int, str] | None


@dataclass(frozen=True)
class Message:
    name: str
    frame_id: int
    length: int
    is_extended_frame: bool
    multiplexed: bool
    signals: tuple[Signal, ...]

    def is_multiplexed(self) -> bool:
        return self.multiplexed

    def get_signal_by_name(self, name: str) -> Signal:
        for s in self.signals:
            if s.name == name:
                return s
        raise KeyError(name)


@dataclass(frozen=True)
class Summary:
    version: str | None
    messages: tuple[Message, ...]
    value_tables: dict[str, dict[int, str]]

    def get_message_by_name(self, name: str) -> Message:
        for m in self.messages:
            if m.name == name:
                return m
        raise KeyError(name)


def of_database(db) -> Summary:
    """The summary of a cantools database."""
    messages = tuple(Message(m.name, m.frame_id, m.length, m.is_extended_frame, m.is_multiplexed(), tuple(
        Signal(s.name, s.start, s.length, s.byte_order, s.is_signed, s.scale, s.offset, s.is_float, s.unit,
               None if s.choices is None else {int(k): str(v) for k, v in s.choices.items()})
        for s in m.signals)) for m in db.messages)
    tables = {str(name): {int(k): str(v) for k, v in t.items()} for name, t in db.dbc.value_tables.items()}
    return Summary(db.version, messages, tables)


def _to_json(summary: Summary) -> dict:
    return {"version": summary.version, "value_tables": summary.value_tables,
            "messages": [{**m.__dict__, "signals": [s.__dict__ for s in m.signals]} for m in summary.messages]}


def _from_json(data: dict) -> Summary:
    def signal(s: dict) -> Signal:
        choices = s["choices"]
        return Signal(**{**s, "choices": None if choices is None else {int(k): v for k, v in choices.items()}})

    messages = tuple(Message(**{**m, "signals": tuple(signal(s) for s in m["signals"])}) for m in data["messages"])
    tables = {name: {int(k): v for k, v in t.items()} for name, t in data["value_tables"].items()}
    return Summary(data["version"], messages, tables)


def cache_path(dbc: Path) -> Path:
    """Where the summary of this very file (its bytes) under this installation of cantools is kept (cantools is
    told apart by its package file's modification time: an upgrade rewrites it; importlib.metadata would
    cost more than the whole summary)."""
    digest = hashlib.sha256(dbc.read_bytes()).hexdigest()[:16]
    spec = importlib.util.find_spec("cantools")
    try:
        cantools = f"{os.stat(spec.origin).st_mtime_ns:x}" if spec is not None and spec.origin else "none"
    except OSError:
        cantools = "none"
    return dbc.parent / "__pycache__" / f"{dbc.stem}.{digest}.cantools-{cantools}.v{FORMAT}.json"


def load(dbc: Path, database: Callable[[], object]) -> Summary:
    """The summary of ``dbc``: from its cache file, or from ``database()`` (cantools), saved for the next process.
    A cache that cannot be read or written (a read-only install) only means parsing every time."""
    path = cache_path(dbc)
    try:
        return _from_json(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError):
        pass
    summary = of_database(database())
    tmp = None
    try:
        path.parent.mkdir(exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(_to_json(summary), f)
        os.replace(tmp, path)  # whole or not at all: a process reading meanwhile never sees half a file
    except OSError:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
    return summary
