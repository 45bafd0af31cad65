"""What the figures measure beyond the metrics: backlash width from a triangle, frequency response from a chirp.

Both work on logged telemetry only (the DSP's encoders and reference), as they would on the bench.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np



@dataclass(frozen=True)
class Backlash:
    width_motor_rad: float  # total gap 2·alpha at the motor side
    width_flap_rad: float  # the same at the flap: 2·alpha/eta
    up_offset_rad: float  # median of theta - eta·theta_s while moving up (motor side)
    down_offset_rad: float
    samples_used: int


def backlash_width(t: np.ndarray, theta_rad: np.ndarray, theta_s_rad: np.ndarray, gear_ratio: float,
                   reference_rate: np.ndarray, settle_fraction: float = 0.25, load_torque_nm: np.ndarray | None = None,
                   mesh_stiffness_nm_per_rad: float | None = None) -> Backlash:
    """The gap from slow reversals under a load that opposes the motion: while the flap moves up the
    motor leads by alpha, while it moves down it trails by alpha. Offsets are compared at the same
    flap angles; the first ``settle_fraction`` of each sweep, where the motor crosses the gap, is left
    out. Given the load torque and the mesh stiffness k_T (motor side), the mesh's elastic wind-up
    under the load, T/(eta·k_T), is taken off.
    """
    delta = theta_rad - gear_ratio * theta_s_rad
    if load_torque_nm is not None and mesh_stiffness_nm_per_rad:
        delta = delta - load_torque_nm / (gear_ratio * mesh_stiffness_nm_per_rad)
    direction = np.sign(reference_rate)
    keep = np.zeros(t.size, dtype=bool)
    edges = np.flatnonzero(np.diff(direction) != 0) + 1
    bounds = np.concatenate([[0], edges, [t.size]])
    for a, b in zip(bounds[:-1], bounds[1:]):
        if direction[a] == 0 or b - a < 8:
            continue
        keep[a + int(settle_fraction * (b - a)):b] = True
    up, down = keep & (direction > 0), keep & (direction < 0)
    if up.sum() < 8 or down.sum() < 8:
        raise ValueError("expected slow reversals in both directions (a triangle profile), but found too few samples")
    # common flap-angle band, binned: the difference of medians at equal angles
    lo = max(theta_s_rad[up].min(), theta_s_rad[down].min())
    hi = min(theta_s_rad[up].max(), theta_s_rad[down].max())
    bins = np.linspace(lo, hi, 21)
    widths = []
    for x0, x1 in zip(bins[:-1], bins[1:]):
        u = up & (theta_s_rad >= x0) & (theta_s_rad < x1)
        d = down & (theta_s_rad >= x0) & (theta_s_rad < x1)
        if u.sum() >= 3 and d.sum() >= 3:
            widths.append(np.median(delta[u]) - np.median(delta[d]))
    if not widths:
        raise ValueError("the up and down sweeps cover no common flap angles")
    width = float(np.median(widths))
    return Backlash(width, width / gear_ratio, float(np.median(delta[up])), float(np.median(delta[down])),
                    int(up.sum() + down.sum()))


@dataclass(frozen=True)
class FrequencyResponse:
    frequency_hz: np.ndarray
    gain: np.ndarray
    phase_deg: np.ndarray  # of theta_s relative to theta_s* (negative: lagging)

    def bandwidth_hz(self, level_db: float = -3.0) -> float | None:
        """The first frequency where the gain falls below ``level_db`` (interpolated in dB); None if it never does."""
        db = 20.0 * np.log10(self.gain)
        below = np.flatnonzero(db < level_db)
        if below.size == 0:
            return None
        i = below[0]
        if i == 0:
            return float(self.frequency_hz[0])
        f0, f1, d0, d1 = self.frequency_hz[i - 1], self.frequency_hz[i], db[i - 1], db[i]
        return float(f0 + (level_db - d0) * (f1 - f0) / (d1 - d0))


class ChirpResponse:
    """Gain and phase along a linear chirp, from the telemetry added block by block (in time order):
    at each of ``points`` frequencies, sine fits at the instantaneous frequency over a window of a few
    cycles around the time the chirp passes it (bench.metrics_stream.SineFits: fit_sine's least squares
    updated a block at a time). Memory: three numbers a window, whatever the run's length."""

    def __init__(self, f0_hz: float, f1_hz: float, sweep_s: float, cycles_per_window: float = 4.0, points: int = 40):
        from .metrics_stream import SineFits

        self.windows = []
        for f in np.geomspace(max(f0_hz, 1e-3), f1_hz, points):
            tc = (f - f0_hz) / (f1_hz - f0_hz) * sweep_s
            half = 0.5 * cycles_per_window / f
            # the chirp's phase within the window is close to 2·pi·f·t: fit at f in local time
            self.windows.append((f, tc, half, SineFits(f, 2, t_shift=tc)))

    def add(self, t: np.ndarray, y: np.ndarray, ref: np.ndarray) -> None:
        if not t.size:
            return
        for _, tc, half, fits in self.windows:
            if tc + half < t[0] or tc - half > t[-1]:
                continue
            window = (t >= tc - half) & (t <= tc + half)
            fits.add(t[window], y[window], ref[window])

    def result(self, t_first: float, t_last: float) -> FrequencyResponse:
        """The windows the run covered whole (from ``t_first`` to ``t_last``) with 16 samples or more."""
        freqs, gains, phases = [], [], []
        for f, tc, half, fits in self.windows:
            if fits.n < 16 or tc - half < t_first or tc + half > t_last:
                continue
            fy, fr = fits.fits()
            lag = math.degrees(fy.phase_rad - fr.phase_rad)
            freqs.append(f)
            gains.append(fy.amplitude / fr.amplitude)
            phases.append((lag + 180.0) % 360.0 - 180.0)
        return FrequencyResponse(np.array(freqs), np.array(gains), np.array(phases))


def chirp_response(t: np.ndarray, y: np.ndarray, ref: np.ndarray, f0_hz: float, f1_hz: float, sweep_s: float,
                   cycles_per_window: float = 4.0, points: int = 40) -> FrequencyResponse:
    """:class:`ChirpResponse` of series held whole."""
    response = ChirpResponse(f0_hz, f1_hz, sweep_s, cycles_per_window, points)
    response.add(t, y, ref)
    return response.result(float(t[0]), float(t[-1]))
