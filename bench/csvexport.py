"""``bench export --format csv``: one row per EMA sample with the load simulator's sample of the same
counter, written as the log streams past, in memory bounded whatever the run's length.

Both topics come in counter order (bench/ordered.py). An EMA block is written once the load
simulator's stream has passed its last counter, so each row finds the load's sample as a whole read
would (the last one logged, if several). A load stream that lags further than :data:`LAG_ROWS`
behind (or has stopped) does not hold the EMA's rows back: those rows are written with what arrived,
and a load sample that comes after its row was written is counted in ``late``.
"""

from __future__ import annotations

import csv

import numpy as np

from . import mcaplog, schemas
from .ordered import Ordered

LAG_ROWS = 32768  # EMA rows held at most while the load simulator's stream catches up
CSV_ROWS = 8192  # rows formatted at a time
HOLD, BLOCK = 2048, 4096  # each stream's reordering (bench/ordered.py): smaller than a report's, as rows are cheap


class CsvJoin:
    """EMA and load blocks in counter order in, CSV rows out through ``writer``."""

    def __init__(self, writer, controller: str | None = None):
        self.w = writer
        self.controller = controller  # the run's: the header names its two terms as frame D does (s1_rad, ...)
        self.ema: list[dict[str, np.ndarray]] = []
        self.ema_rows = 0
        self.load: dict[str, np.ndarray] | None = None  # rows not yet passed by the EMA's
        self.load_upto = None  # the highest load counter seen
        self.header = None
        self.names: list[str] = []  # the load's fields in the rows
        self.rows = 0
        self.late = 0
        self.written_upto = None  # the highest EMA counter written

    def add_load(self, b: dict[str, np.ndarray]) -> None:
        counters = b["sample_counter"]
        if self.written_upto is not None:
            self.late += int(np.count_nonzero(counters < self.written_upto))
        if self.load is None:
            self.load = b
        else:
            self.load = {k: np.concatenate([self.load[k], b[k]]) for k in self.load}
        self.load_upto = int(counters[-1])
        self._drain(final=False)

    def add_ema(self, b: dict[str, np.ndarray]) -> None:
        self.ema.append(b)
        self.ema_rows += b["sample_counter"].size
        self._drain(final=False)

    def finish(self) -> int:
        self._drain(final=True)
        return self.rows

    def _drain(self, final: bool) -> None:
        while self.ema:
            block = self.ema[0]
            last = int(block["sample_counter"][-1])
            ready = final or (self.load_upto is not None and self.load_upto > last) or self.ema_rows > LAG_ROWS
            if not ready:
                return
            self.ema.pop(0)
            self.ema_rows -= block["sample_counter"].size
            self._write(block)

    def _write(self, ema: dict[str, np.ndarray]) -> None:
        load = self.load
        if self.header is None:
            self.names = [n for n in (load or {}) if n not in ("sample_counter", "t_s")]
            self.header = [schemas.logged_name(n, self.controller) for n in ema] + [f"load_{n}" for n in self.names]
            self.w.writerow(self.header)
        counters = ema["sample_counter"]
        if load is not None and self.names:
            at = np.searchsorted(load["sample_counter"], counters, side="right") - 1
            matched = (at >= 0) & (load["sample_counter"][np.maximum(at, 0)] == counters)
        for a in range(0, counters.size, CSV_ROWS):
            b = min(a + CSV_ROWS, counters.size)
            cells = [ema[n][a:b].tolist() for n in ema]
            if self.names:
                if load is None:
                    cells += [[""] * (b - a) for _ in self.names]
                else:
                    hit, rows = matched[a:b].tolist(), np.maximum(at[a:b], 0)
                    for n in self.names:
                        cells.append([v if m else "" for v, m in zip(load[n][rows].tolist(), hit)])
            self.w.writerows(zip(*cells))
        self.rows += counters.size
        self.written_upto = int(counters[-1])
        if load is not None:  # the load's rows the next EMA rows cannot need (a duplicate counter may)
            keep = load["sample_counter"] >= self.written_upto
            self.load = {k: v[keep] for k, v in load.items()} if np.any(keep) else None


def export(path: str, f) -> CsvJoin:
    """``path``'s telemetry as CSV into the text file ``f``; returns the join (its ``rows``, ``late``)."""
    controller = mcaplog.read(path, topics=set(), until_data=True).metadata.get("run", {}).get("controller")
    join = CsvJoin(csv.writer(f), controller)
    ema, load = Ordered(join.add_ema, HOLD, BLOCK), Ordered(join.add_load, HOLD, BLOCK)
    mcaplog.read(path, topics=set(), blocks={"/ema/telemetry": ema.add, "/load_sim/telemetry": load.add})
    load.finish()
    ema.finish()
    join.finish()
    return join
