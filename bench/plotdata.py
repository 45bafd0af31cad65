"""What the report's figures draw of a run, built block by block as its telemetry streams past, in
memory bounded whatever the run's length (bench/figures.py draws it; no matplotlib here).

A time series is kept as its min/max envelope (:class:`Envelope`): for a run of at most
:data:`MAX_LINE_POINTS` samples the series itself, else each bucket's lowest and highest sample, the
very points bench/figures.py ``envelope`` picks from the whole series. The phase plane, a curve in two
dimensions, is kept whole up to as many points, else as the cells of a :data:`RASTER` x RASTER grid
its line passes through (:class:`Trail`), over the ranges a first pass found.
"""

from __future__ import annotations

import math

import numpy as np

MAX_LINE_POINTS = 20_000  # 10 000 buckets: ten or more a pixel column of a 9-inch figure at 110 dpi
RASTER = 400  # cells a side of a long phase plane: about a pixel each in its figure (6 x 5 in at 110 dpi)
SERIES = ("theta_s_ref_rad", "theta_s_rad", "error_rad", "i_q_a", "i_q_ref_a", "i_d_a")


class Envelope:
    """The points bench.figures.envelope keeps of an ``n``-sample series, from blocks in order."""

    def __init__(self, n: int, max_points: int | None = None):
        max_points = MAX_LINE_POINTS if max_points is None else max_points
        self.whole = n <= max_points
        self.per = 1 if self.whole else -(-n // (max_points // 2))
        self._x: list[np.ndarray] = []  # the blocks of a series drawn whole
        self._y: list[np.ndarray] = []
        buckets = 0 if self.whole else -(-n // self.per)
        self._ex, self._ey = np.empty(2 * buckets), np.empty(2 * buckets)  # each bucket's two points, in time order
        self._closed = 0
        self.seen = 0
        self._open = None  # the bucket that spans blocks: [x_lo, y_lo, i_lo, x_hi, y_hi, i_hi]

    def add(self, x: np.ndarray, y: np.ndarray) -> None:
        if self.whole:
            self._x.append(np.array(x))
            self._y.append(np.array(y))
            self.seen += y.size
            return
        start, per = self.seen, self.per
        self.seen += y.size
        # the buckets this block touches: the first may be open from the last block, the last may stay open
        first = start // per
        edges = np.arange(first * per, start + y.size + per, per)
        cuts = np.clip(edges - start, 0, y.size)
        for a, b in zip(cuts[:-1], cuts[1:]):
            if b <= a:
                continue
            lo, hi = a + int(np.argmin(y[a:b])), a + int(np.argmax(y[a:b]))
            self._merge(x, y, lo, hi, start)
            if (start + b) % per == 0:  # the bucket is full
                self._close()

    def _merge(self, x, y, lo: int, hi: int, start: int) -> None:
        cand = [x[lo], y[lo], start + lo, x[hi], y[hi], start + hi]
        if self._open is None:
            self._open = cand
            return
        o = self._open  # the earlier sample wins a tie, as argmin and argmax do
        if cand[1] < o[1]:
            o[0:3] = cand[0:3]
        if cand[4] > o[4]:
            o[3:6] = cand[3:6]

    def _close(self) -> None:
        if self._open is None:
            return
        x_lo, y_lo, i_lo, x_hi, y_hi, i_hi = self._open
        first, second = ((x_lo, y_lo), (x_hi, y_hi)) if i_lo <= i_hi else ((x_hi, y_hi), (x_lo, y_lo))
        k = 2 * self._closed
        self._ex[k], self._ey[k] = first
        self._ex[k + 1], self._ey[k + 1] = second
        self._closed += 1
        self._open = None

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.whole:
            self._close()
            return self._ex[:2 * self._closed], self._ey[:2 * self._closed]
        if not self._x:
            return np.empty(0), np.empty(0)
        return np.concatenate(self._x), np.concatenate(self._y)


class Gradient:
    """np.gradient(f, t) of a series added block by block, exactly: each block's values as they are known
    (a sample's needs the next one). ``uniform``: numpy's formula for equal intervals (it looks at the
    whole series' intervals to choose)."""

    def __init__(self, uniform: bool):
        self.uniform = uniform
        self._t = np.empty(0)
        self._f = np.empty(0)
        self.started = False

    def add(self, t: np.ndarray, f: np.ndarray) -> np.ndarray:
        """The gradient at the samples before this block's last one (and this block's first, if it starts the series)."""
        tt, ff = np.concatenate([self._t, t]), np.concatenate([self._f, f])
        out = []
        if not self.started and tt.size >= 2:
            out.append([(ff[1] - ff[0]) / (tt[1] - tt[0])])
            self.started = True
        if tt.size >= 3:
            out.append(self._interior(tt, ff))
        self._t, self._f = tt[-2:].copy(), ff[-2:].copy()  # copies: a view would keep the block alive
        return np.concatenate(out) if out else np.empty(0)

    def _interior(self, t: np.ndarray, f: np.ndarray) -> np.ndarray:
        dx = np.diff(t)
        if self.uniform:
            return (f[2:] - f[:-2]) / (2.0 * dx[0])
        dx1, dx2 = dx[:-1], dx[1:]
        a = -(dx2) / (dx1 * (dx1 + dx2))
        b = (dx2 - dx1) / (dx1 * dx2)
        c = dx1 / (dx2 * (dx1 + dx2))
        return a * f[:-2] + b * f[1:-1] + c * f[2:]

    def finish(self) -> np.ndarray:
        """The last sample's (a one-sided difference, as numpy's edge)."""
        if self._t.size < 2:
            return np.empty(0)
        return np.array([(self._f[1] - self._f[0]) / (self._t[1] - self._t[0])])


class Range:
    """Lowest and highest of what is added (finite values only)."""

    def __init__(self):
        self.lo, self.hi = math.inf, -math.inf

    def add(self, x: np.ndarray) -> None:
        x = x[np.isfinite(x)]
        if x.size:
            self.lo, self.hi = min(self.lo, float(x.min())), max(self.hi, float(x.max()))

    def extent(self) -> tuple[float, float]:
        if not self.lo <= self.hi:
            return -1.0, 1.0
        if self.lo == self.hi:
            return self.lo - 0.5, self.hi + 0.5
        return self.lo, self.hi


class PhaseRange:
    """First pass: the ranges of e = θs* − θs and of ė, for the phase plane's grid."""

    def __init__(self, uniform: bool):
        self.rate = Gradient(uniform)
        self.e, self.de = Range(), Range()

    def add(self, b: dict[str, np.ndarray]) -> None:
        e = b["theta_s_ref_rad"] - b["theta_s_rad"]
        self.e.add(e)
        self.de.add(self.rate.add(b["t_s"], e))

    def finish(self) -> None:
        self.de.add(self.rate.finish())


class Trail:
    """The phase plane's curve: its points (at most ``max_points``), else the cells of a grid over
    ``extent`` = (x0, x1, y0, y1) that its line segments pass through."""

    SEGMENTS = 512  # segments drawn into the grid at a time: bounded work arrays

    def __init__(self, n: int, extent: tuple[float, float, float, float] | None, max_points: int | None = None,
                 cells: int = RASTER):
        self.whole = n <= (MAX_LINE_POINTS if max_points is None else max_points) or extent is None
        self.extent = extent
        self.cells = cells
        self._x: list[np.ndarray] = []
        self._y: list[np.ndarray] = []
        self.grid = None if self.whole else np.zeros((cells, cells), dtype=bool)  # [row = y, column = x]
        self._last = None  # the previous point, in cells

    def add(self, x: np.ndarray, y: np.ndarray) -> None:
        if not x.size:
            return
        if self.whole:
            self._x.append(np.array(x))
            self._y.append(np.array(y))
            return
        x0, x1, y0, y1 = self.extent
        cx = (x - x0) / (x1 - x0) * (self.cells - 1)
        cy = (y - y0) / (y1 - y0) * (self.cells - 1)
        if self._last is not None:
            cx, cy = np.concatenate(([self._last[0]], cx)), np.concatenate(([self._last[1]], cy))
        self._last = (cx[-1], cy[-1])
        if cx.size == 1:
            self._mark(cx, cy)
        for a in range(0, cx.size - 1, self.SEGMENTS):
            self._segments(cx[a:a + self.SEGMENTS + 1], cy[a:a + self.SEGMENTS + 1])

    def _segments(self, cx: np.ndarray, cy: np.ndarray) -> None:
        dx, dy = np.diff(cx), np.diff(cy)
        steps = np.maximum(np.ceil(np.maximum(np.abs(dx), np.abs(dy))), 1).astype(np.int64)
        steps = np.minimum(steps, 2 * self.cells)  # a segment crosses the grid in that many cells at most
        seg = np.repeat(np.arange(dx.size), steps + 1)
        frac = (np.arange(seg.size) - np.repeat(np.cumsum(steps + 1) - (steps + 1), steps + 1)) / steps[seg]
        self._mark(cx[seg] + frac * dx[seg], cy[seg] + frac * dy[seg])

    def _mark(self, cx: np.ndarray, cy: np.ndarray) -> None:
        ok = np.isfinite(cx) & np.isfinite(cy)
        ix = np.clip(np.rint(cx[ok]).astype(np.int64), 0, self.cells - 1)
        iy = np.clip(np.rint(cy[ok]).astype(np.int64), 0, self.cells - 1)
        self.grid[iy, ix] = True

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        if not self._x:
            return np.empty(0), np.empty(0)
        return np.concatenate(self._x), np.concatenate(self._y)

    @property
    def image_extent(self) -> tuple[float, float, float, float]:
        """The grid's (left, right, bottom, top) for imshow: cell k's centre at the value k stands for."""
        x0, x1, y0, y1 = self.extent
        hx, hy = (x1 - x0) / (self.cells - 1) / 2, (y1 - y0) / (self.cells - 1) / 2
        return x0 - hx, x1 + hx, y0 - hy, y1 + hy


class Plots:
    """Everything the report's time-series figures and phase plane draw of one run, from its blocks
    in counter order; ``n`` samples in all, ``phase_extent`` from a first pass (None: keep the curve)."""

    def __init__(self, n: int, uniform: bool, phase_extent=None):
        self.series = {name: Envelope(n) for name in SERIES}
        self.rate = Gradient(uniform)
        self.phase = Trail(n, phase_extent)
        self._e_pending = np.empty(0)  # errors whose rate is not known yet (the block's last)

    def add(self, b: dict[str, np.ndarray]) -> None:
        t = b["t_s"]
        e = b["theta_s_ref_rad"] - b["theta_s_rad"]
        for name in SERIES:
            self.series[name].add(t, e if name == "error_rad" else b[name])
        de = self.rate.add(t, e)
        es = np.concatenate([self._e_pending, e])
        self.phase.add(es[:de.size], de)
        self._e_pending = es[de.size:]

    def finish(self) -> "Plots":
        de = self.rate.finish()
        self.phase.add(self._e_pending[:de.size], de)
        self._e_pending = np.empty(0)
        return self

    def trace(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        return self.series[name].points()


def trail_of(x: np.ndarray, y: np.ndarray) -> Trail:
    """The Trail of a curve held whole (a triangle's backlash loop): drawn from a grid past MAX_LINE_POINTS."""
    rx, ry = Range(), Range()
    rx.add(x)
    ry.add(y)
    trail = Trail(x.size, (*rx.extent(), *ry.extent()))
    trail.add(x, y)
    return trail


def of_columns(ema: dict[str, np.ndarray]) -> Plots:
    """The plots of a run held in memory (bench/rundata.py): the same, from one block."""
    from .metrics_stream import Survey

    survey = Survey()
    survey.add(ema)
    return _plots(survey, [ema])


def _plots(survey, blocks) -> Plots:
    plots = Plots(survey.n, survey.uniform)
    for b in blocks:
        plots.add(b)
    return plots.finish()
