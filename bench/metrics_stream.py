"""The metrics of bench/metrics.py computed from a run's telemetry block by block, in memory bounded
whatever the run's length: what ``bench report`` and ``compare`` judge a long log with.

Every metric is :func:`bench.metrics.compute`'s definition, on the same samples in the same order
(bench/ordered.py). Extremes, counts, crossings and the settling time are exact; sums (the chattering,
the means and RMS) add block by block where numpy adds pairwise, and the sine fits solve the same
least squares by a QR updated block by block (R and Qᵀb of the stacked blocks), so those agree within
float rounding (tests/test_report_stream.py holds them to 1e-9 relative on real logs). What a window
needs to know of the whole run (its first and last time, its sample count) comes from a first pass
(:class:`Survey`). ``hf_current_rms_a`` from the telemetry (only above 1 kHz) is the one metric of the
whole series at once: exact up to :data:`HF_WHOLE_SAMPLES`, past that the mean square of
:data:`HF_WHOLE_SAMPLES`-sample windows (docs/RELIABILITY.md gives the difference measured).
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from . import metrics as m
from .ordered import Ordered

HF_WHOLE_SAMPLES = 1 << 21  # 16 MB of i_q and its spectrum: 17 min at 2 kHz, the smallest rate that has the band


class Survey:
    """The first pass: sample count, first and last device time, the sample intervals (for their exact median)."""

    def __init__(self):
        self.n = 0
        self.t_first = math.nan
        self.t_last = math.nan
        self.intervals: Counter = Counter()  # a handful of distinct values: t_s is counter / telemetry_hz

    def add(self, b: dict[str, np.ndarray]) -> None:
        t = b["t_s"]
        if not self.n:
            self.t_first = float(t[0])
            diffs = np.diff(t)
        else:
            diffs = np.diff(np.concatenate(([self.t_last], t)))
        values, counts = np.unique(diffs, return_counts=True)
        self.intervals.update(dict(zip(values.tolist(), counts.tolist())))
        self.n += t.size
        self.t_last = float(t[-1])

    @property
    def duration_s(self) -> float:
        return self.t_last - self.t_first

    @property
    def uniform(self) -> bool:
        """All intervals equal (numpy's gradient then takes its uniform formula)."""
        return len(self.intervals) == 1

    @property
    def median_interval_s(self) -> float:
        """np.median(np.diff(t)), exactly, from the intervals' counts."""
        total = sum(self.intervals.values())
        if not total:
            return math.nan
        keys = sorted(self.intervals)
        want = (total - 1) // 2, total // 2  # the middle one, or the middle two
        found, seen = [], 0
        for k in keys:
            seen += self.intervals[k]
            while len(found) < 2 and want[len(found)] < seen:
                found.append(k)
        return found[0] if total % 2 else (found[0] + found[1]) / 2

    @property
    def sample_rate_hz(self) -> float:
        return 1.0 / self.median_interval_s if self.n > 1 else math.nan


class Sums:
    """Count, sum, sum of squares, min and max of the values added."""

    def __init__(self):
        self.n, self.sum, self.sum2, self.lo, self.hi = 0, 0.0, 0.0, math.inf, -math.inf

    def add(self, x: np.ndarray) -> None:
        if x.size:
            self.n += x.size
            self.sum += float(x.sum())
            self.sum2 += float(np.square(x).sum())
            self.lo, self.hi = min(self.lo, float(x.min())), max(self.hi, float(x.max()))

    @property
    def mean(self) -> float:
        return self.sum / self.n if self.n else math.nan

    @property
    def rms(self) -> float:
        return math.sqrt(self.sum2 / self.n) if self.n else math.nan

    @property
    def max_abs(self) -> float:
        return max(abs(self.lo), abs(self.hi)) if self.n else math.nan


class SineFits:
    """Least-squares fits of offset + A·sin(2πft + φ) to several series at once, at the known
    frequency, over samples added block by block: bench.metrics.fit_sine's answer."""

    def __init__(self, frequency_hz: float, series: int, t_shift: float = 0.0):
        self.w, self.t_shift = 2.0 * math.pi * frequency_hz, t_shift
        self.r = np.zeros((0, 3))
        self.qtb = np.zeros((0, series))
        self.n = 0

    def add(self, t: np.ndarray, *ys: np.ndarray) -> None:
        if not t.size:
            return
        tt = t - self.t_shift if self.t_shift else t
        basis = np.column_stack([np.sin(self.w * tt), np.cos(self.w * tt), np.ones_like(tt)])
        q, self.r = np.linalg.qr(np.vstack([self.r, basis]))
        self.qtb = q.T @ np.vstack([self.qtb, np.column_stack(ys)])
        self.n += t.size

    def fits(self) -> list[m.SineFit]:
        (coef, *_) = np.linalg.lstsq(self.r, self.qtb, rcond=None)  # the min-norm answer, as lstsq on the whole
        return [m.SineFit(math.hypot(a, b), math.atan2(b, a), float(c)) for a, b, c in coef.T]


def lag_of(fy: m.SineFit, fr: m.SineFit) -> tuple[float, float]:
    """bench.metrics.gain_and_phase_lag from the two fits."""
    return m.gain_and_lag_of_fits(fy, fr)


class _Crossing:
    """bench.metrics._first_crossing, a sample at a time: the first time y reaches ``level``."""

    def __init__(self, level: float):
        self.level, self.at, self.prev = level, None, None

    def add(self, t: np.ndarray, y: np.ndarray) -> None:
        if self.at is None and t.size:
            above = np.flatnonzero(y >= self.level)
            if above.size:
                i = int(above[0])
                if i == 0 and self.prev is None:
                    self.at = float(t[0])
                else:
                    t0, y0 = (t[i - 1], y[i - 1]) if i else self.prev
                    self.at = m._first_crossing(np.array([t0, t[i]]), np.array([y0, y[i]]), self.level)
            self.prev = (t[-1], y[-1])

    @property
    def time(self) -> float:
        return math.nan if self.at is None else self.at


class MetricsStream:
    """``add(block)`` the EMA's telemetry in counter order; :meth:`result` is bench.metrics.compute's."""

    def __init__(self, survey: Survey, reference_kind: str, reference_params: dict[str, float], gear_ratio: float,
                 alpha_rad: float, sample_rate_hz: float | None = None):
        """``sample_rate_hz``: the telemetry's rate as the run knows it (the runner's); else 1/median interval."""
        if survey.n < 2:
            raise ValueError(f"expected at least 2 samples to compute metrics, but got {survey.n}")
        if reference_kind not in ("step", "sinusoid", "multistep", "triangle", "chirp"):
            raise ValueError("expected a reference kind step, sinusoid, multistep, triangle or chirp, "
                             f"but got '{reference_kind}'")
        self.s, self.kind, self.p, self.gear, self.alpha = survey, reference_kind, reference_params, gear_ratio, alpha_rad
        self.duration = survey.duration_s
        self.peak_iq = self.peak_u = -math.inf
        self.sat_v = self.sat_i = 0
        self.variation, self.last_iq_ref = 0.0, None
        self.crossings, self.side = 0, 0
        rate = survey.sample_rate_hz if sample_rate_hz is None else sample_rate_hz
        self.hf = _HfRms(survey.n, rate) if m.sees_band(rate) else None
        if reference_kind == "step":
            self.t_step = reference_params.get("start_s", 0.0)
            self.y0 = reference_params.get("offset_rad", 0.0)
            self.target = self.y0 + reference_params["amplitude_rad"]
            self.amp = self.target - self.y0
            self.rise = (_Crossing(0.1), _Crossing(0.9))
            self.yn_max, self.any_masked = -math.inf, False
            self.ever_outside, self.pending, self.settled_at = False, False, math.nan
            self.hold_from = survey.t_last - m.HOLD_FRACTION * self.duration
            self.hold, self.hold_y = Sums(), Sums()  # y - target (its mean), y itself (its extremes)
        elif reference_kind == "sinusoid":
            f = reference_params["frequency_hz"]
            self.window_from = survey.t_first + 1.0 / f
            self.err_window, self.err_all = Sums(), Sums()
            self.fit_window, self.fit_all = SineFits(f, 2), SineFits(f, 2)
        else:
            self.window_from = survey.t_first + min(m.TRACKING_SETTLE_S, 0.1 * self.duration)
            self.err_window = Sums()

    def add(self, b: dict[str, np.ndarray]) -> None:
        t, y, ref, iq = b["t_s"], b["theta_s_rad"], b["theta_s_ref_rad"], b["i_q_a"]
        self._common(b, t, y, iq)
        if self.kind == "step":
            self._step(t, y)
        elif self.kind == "sinusoid":
            w = t >= self.window_from
            self.err_window.add(y[w] - ref[w])
            self.err_all.add(y - ref)
            self.fit_window.add(t[w], y[w], ref[w])
            self.fit_all.add(t, y, ref)
        else:
            w = t >= self.window_from
            self.err_window.add(y[w] - ref[w])

    def _common(self, b, t, y, iq) -> None:
        self.peak_iq = max(self.peak_iq, float(np.max(np.abs(iq))))
        self.peak_u = max(self.peak_u, float(np.max(np.hypot(b["u_d_v"], b["u_q_v"]))))
        self.sat_v += int(np.count_nonzero(b["voltage_saturated"] > m.SAT_TOLERANCE))
        self.sat_i += int(np.count_nonzero(b["current_saturated"] > m.SAT_TOLERANCE))
        cmd = b["i_q_ref_a"]
        joined = cmd if self.last_iq_ref is None else np.concatenate(([self.last_iq_ref], cmd))
        self.variation += float(np.abs(np.diff(joined)).sum())
        self.last_iq_ref = cmd[-1]
        delta = b["theta_rad"] - self.gear * y
        side = np.where(delta > self.alpha, 1, np.where(delta < -self.alpha, -1, 0))
        contact = side[side != 0]
        if contact.size:
            if self.side:
                contact = np.concatenate(([self.side], contact))
            self.crossings += int(np.count_nonzero(np.diff(contact) != 0))
            self.side = int(contact[-1])
        if self.hf is not None:
            self.hf.add(iq)

    def _step(self, t, y) -> None:
        hold = t >= self.hold_from
        self.hold.add(y[hold] - self.target)
        self.hold_y.add(y[hold])
        if self.target == self.y0:
            return
        masked = t >= self.t_step
        tt, yn = t[masked], (y[masked] - self.y0) / self.amp
        if not tt.size:
            return
        self.any_masked = True
        for crossing in self.rise:
            crossing.add(tt, yn)
        self.yn_max = max(self.yn_max, float(yn.max()))
        outside = np.flatnonzero(np.abs(yn - 1.0) > m.SETTLING_BAND)
        if self.pending:  # the sample after the last one outside the band is this block's first
            self.settled_at, self.pending = float(tt[0]), False
        if outside.size:
            self.ever_outside = True
            last = int(outside[-1])
            if last == tt.size - 1:
                self.pending = True
            else:
                self.settled_at = float(tt[last + 1])

    def result(self) -> m.Metrics:
        n, duration = self.s.n, self.duration
        common = dict(
            peak_iq_a=self.peak_iq, peak_voltage_v=self.peak_u,
            voltage_saturated_frac=self.sat_v / n, current_saturated_frac=self.sat_i / n,
            chattering_a_per_s=self.variation / duration if duration > 0 else math.nan,
            hf_current_rms_a=self.hf.result() if self.hf is not None else None,
            gap_crossings_per_s=self.crossings / duration,
        )
        if self.kind == "step":
            if self.target != self.y0:
                if not self.any_masked:
                    raise ValueError("zero-size array to reduction operation maximum which has no identity")
                info = m.StepInfo(self.rise[1].time - self.rise[0].time, max(0.0, self.yn_max - 1.0) * 100.0,
                                  0.0 if not self.ever_outside else (math.nan if self.pending
                                                                     else self.settled_at - self.t_step))
            else:
                info = m.StepInfo(math.nan, math.nan, math.nan)
            return m.Metrics(rise_time_s=info.rise_time_s, overshoot_pct=info.overshoot_pct,
                             settling_time_s=info.settling_time_s, steady_state_error_rad=self.hold.mean,
                             limit_cycle_rad=float(self.hold_y.hi - self.hold_y.lo) / 2.0, **common)
        if self.kind == "sinusoid":
            use_window = self.err_window.n >= 8
            err = self.err_window if use_window else self.err_all
            fy, fr = (self.fit_window if use_window else self.fit_all).fits()
            gain, lag = lag_of(fy, fr)
            return m.Metrics(rms_error_rad=err.rms, max_error_rad=err.max_abs, gain=gain, phase_lag_deg=lag, **common)
        err = self.err_window
        return m.Metrics(rms_error_rad=err.rms, max_error_rad=err.max_abs, **common)


class LateSamples(ValueError):
    """A sample came too late for bench/ordered.py to put it in place: the stream is not the sorted run."""


def of_blocks(blocks, reference_kind: str, reference_params: dict[str, float], gear_ratio: float, alpha_rad: float,
              sample_rate_hz: float | None = None) -> m.Metrics | None:
    """bench.metrics.compute's metrics of the samples ``blocks()`` gives (a fresh iterator of column blocks
    in arrival order each call: two passes, a :class:`Survey` then the metrics), in memory bounded whatever
    their number; None for fewer than 2 samples. Raises :class:`LateSamples` if a sample came more than
    bench/ordered.py's HOLD rows late (the caller sorts the whole run instead)."""
    survey = Survey()
    _ordered_pass(blocks(), survey.add)
    if survey.n < 2:
        return None
    stream = MetricsStream(survey, reference_kind, reference_params, gear_ratio, alpha_rad, sample_rate_hz)
    _ordered_pass(blocks(), stream.add)
    return stream.result()


def _ordered_pass(blocks, deliver) -> None:
    """Every block through bench/ordered.py to ``deliver``, in sample-counter order."""
    ordered = Ordered(deliver)
    for block in blocks:
        ordered.add(block)
    ordered.finish()
    if ordered.late:
        raise LateSamples(f"{ordered.late} sample(s) came more than {ordered.hold} rows after their place")


class _HfRms:
    """bench.metrics.hf_rms of i_q: of the whole series up to HF_WHOLE_SAMPLES, else the mean square
    over consecutive windows of that many samples (each window's own FFT)."""

    def __init__(self, n: int, rate_hz: float):
        self.rate = rate_hz
        self.size = min(n, HF_WHOLE_SAMPLES)
        self.buf = np.empty(self.size)
        self.fill = 0
        self.windows: list[tuple[float, int]] = []  # (RMS above the cut-off, samples) of each window

    def add(self, x: np.ndarray) -> None:
        while x.size:
            take = min(x.size, self.size - self.fill)
            self.buf[self.fill:self.fill + take] = x[:take]
            self.fill += take
            x = x[take:]
            if self.fill == self.size:
                self._window(self.buf)

    def _window(self, x: np.ndarray) -> None:
        self.windows.append((m.hf_rms(x, self.rate), x.size))
        self.fill = 0

    def result(self) -> float:
        if self.fill:  # the tail of a long series: a window of its own
            self._window(self.buf[:self.fill])
        if len(self.windows) == 1:  # the whole series: hf_rms's own value
            return self.windows[0][0]
        whole = [(v, k) for v, k in self.windows if math.isfinite(v)]
        samples = sum(k for _, k in whole)
        return math.sqrt(sum(v * v * k for v, k in whole) / samples) if samples else math.nan
