"""A batch: the recorder's queued items grouped as the log writer takes them (bench/mcapwriter.py's ``write_batch``).

The recorder's sender builds one from its queues; the writer builds one from a journal's tail when the
bench was killed (bench/journal.py), and so does ``bench recover``: one grouping for all three.
"""

from __future__ import annotations

import numpy as np

from drivers.telemetry import EmaSample, LoadSample
from drivers.transport import Frame, FrameBlock

INT_FIELDS = {"sample_counter", "host_time_ns", "voltage_saturated", "current_saturated"}  # the samples' integers


def sample_dtype(fields: tuple) -> np.dtype:
    """A batch's samples as one structured array: each field at its own type (host ns exact)."""
    return np.dtype([(f, "<i8" if f in INT_FIELDS else "<f8") for f in fields])


def samples_of(items: list, fields: tuple):
    """Samples as rows (plain tuples: pickling a NamedTuple costs five times as much), or, once a block of
    columns is among them, as one structured array in arrival order (``sample_dtype``): one buffer
    to pickle, where a dict of columns costs eight times as much."""
    if not any(type(item) is dict for item in items):
        return [tuple(s) for s in items]
    out = np.empty(sum(len(item["t_s"]) if type(item) is dict else 1 for item in items), sample_dtype(fields))
    at, rows = 0, []
    for item in items + [None]:
        if type(item) is dict or item is None:
            if rows:  # rows between blocks, in their place
                out[at:at + len(rows)] = np.array(rows, dtype=out.dtype)
                at, rows = at + len(rows), []
            if item is not None:
                k = len(item["t_s"])
                for f in fields:
                    out[f][at:at + k] = item[f]
                at += k
        else:
            rows.append(tuple(item))
    return out


def frames_of(items: list) -> list:
    """Frames as plain tuples; reads' blocks of them, one after another, as one ("block", ids, data, lengths,
    host ns a frame): a few arrays to pickle a batch, however many reads it holds."""
    out, blocks = [], []
    for item in items + [None]:
        if isinstance(item, FrameBlock):
            blocks.append(item)
            continue
        if len(blocks) == 1:
            (b,) = blocks
            out.append(("block", b.ids, b.data, b.lens, b.host_time_ns))
        elif blocks:
            out.append(("block", np.concatenate([b.ids for b in blocks]), np.concatenate([b.data for b in blocks]),
                        np.concatenate([b.lens for b in blocks]),
                        np.repeat(np.array([b.host_time_ns for b in blocks], np.int64), [len(b.ids) for b in blocks])))
        blocks = []
        if item is not None:
            out.append(tuple(item))
    return out


def batch(other: list, ema: list, load: list, frames: dict[str, list], through: int = 0) -> dict:
    """The writer's batch of these items, each list in arrival order; ``through``: the journal's records
    it holds, counted from the run's first (bench/journal.py), 0 without a journal."""
    return {"other": other, "ema": samples_of(ema, EmaSample._fields), "load": samples_of(load, LoadSample._fields),
            "frames": {bus: frames_of(items) for bus, items in frames.items()}, "through": through}


def of_records(records) -> dict:
    """A batch of journal records (``(key, item)``, bench/journal.py's ``records``), in their order."""
    other, ema, load, frames = [], [], [], {}
    for key, item in records:
        if key == "ema":
            ema.append(item)
        elif key == "load":
            load.append(item)
        elif key == "other":
            other.append(item)
        else:  # ("frames", bus)
            frames.setdefault(key[1], []).append(item if isinstance(item, FrameBlock) else Frame(*item))
    return batch(other, ema, load, frames)
