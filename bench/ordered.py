"""Blocks of telemetry columns as they are read (the log's order) turned into blocks in sample-counter
order, in bounded memory: what a streaming pass over a run needs (bench/runsummary.py).

The recorder logs samples as they arrive, so the log is in counter order but for a sample or a few
arriving out of turn. The last :data:`HOLD` rows are held back and sorted with what comes next, so
the stream is exactly the stable sort by counter that reading the whole log gives (bench/columns.py),
as long as no sample was logged more than HOLD rows late. One that was is passed on where it came
and counted in ``late``: the caller says so rather than pretending.
"""

from __future__ import annotations

import numpy as np

HOLD = 8192  # rows held back for a late sample to find its place: 8 s at 1 kHz, far beyond a batch
BLOCK = 16384  # rows handed on at a time: numpy's per-call cost is nothing against them


class Ordered:
    """``add(columns)`` blocks in log order; ``deliver(columns)`` gets them in counter order.
    :meth:`finish` hands on the rest."""

    def __init__(self, deliver, hold: int | None = None, block: int | None = None):
        self.deliver = deliver
        self.hold, self.block = HOLD if hold is None else hold, BLOCK if block is None else block
        self._pending: list[dict[str, np.ndarray]] = []
        self._rows = 0
        self.rows = 0  # handed on
        self.late = 0  # samples logged more than ``hold`` rows after their place
        self._last = None  # the highest counter handed on

    def add(self, columns: dict[str, np.ndarray]) -> None:
        n = len(next(iter(columns.values()), ()))
        if not n:
            return
        self._pending.append(columns)
        self._rows += n
        if self._rows >= self.hold + self.block:
            self._release(keep=self.hold)

    def finish(self) -> None:
        self._release(keep=0)

    def _release(self, keep: int) -> None:
        if not self._rows:
            return
        names = list(self._pending[0])
        rows = {k: np.concatenate([b[k] for b in self._pending]) if len(self._pending) > 1 else self._pending[0][k]
                for k in names}
        counter = rows["sample_counter"]
        order = np.argsort(counter, kind="stable")
        if np.any(order[1:] < order[:-1]):
            rows = {k: v[order] for k, v in rows.items()}
            counter = rows["sample_counter"]
        cut = counter.size - keep
        if self._last is not None:
            self.late += int(np.count_nonzero(counter[:cut] < self._last))
        out = {k: v[:cut] for k, v in rows.items()}
        self._pending = [{k: v[cut:] for k, v in rows.items()}] if keep else []
        self._rows = keep
        if cut:
            self._last = max(self._last, int(counter[cut - 1])) if self._last is not None else int(counter[cut - 1])
            self.rows += cut
            self.deliver(out)
