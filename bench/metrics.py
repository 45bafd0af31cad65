"""Test metrics computed from logged signals; every definition is written out in docs/METRICS.md.

Pure functions on numpy arrays (SI units), so the same code judges a simulation, a live bench run
and a replayed log. :func:`compute` returns a frozen :class:`Metrics`; a metric that does not apply
to the profile's reference kind is None.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

HOLD_FRACTION = 0.25  # step: the hold window is the last quarter of the run
SETTLING_BAND = 0.02
HF_CUTOFF_HZ = 500.0
SAT_TOLERANCE = 0.5  # a saturation flag is 0 or 1; >0.5 counts the sample as saturated


@dataclass(frozen=True)
class Metrics:
    rise_time_s: float | None = None
    overshoot_pct: float | None = None
    settling_time_s: float | None = None
    steady_state_error_rad: float | None = None
    limit_cycle_rad: float | None = None
    rms_error_rad: float | None = None
    max_error_rad: float | None = None
    gain: float | None = None
    phase_lag_deg: float | None = None
    peak_iq_a: float | None = None
    peak_voltage_v: float | None = None
    voltage_saturated_frac: float | None = None
    current_saturated_frac: float | None = None
    chattering_a_per_s: float | None = None
    hf_current_rms_a: float | None = None
    gap_crossings_per_s: float | None = None

    def as_dict(self) -> dict[str, float | None]:
        return {k: (None if v is None or not math.isfinite(v) else float(v)) for k, v in dataclasses.asdict(self).items()}


@dataclass(frozen=True)
class StepInfo:
    rise_time_s: float
    overshoot_pct: float
    settling_time_s: float


def _first_crossing(t: np.ndarray, y: np.ndarray, level: float) -> float:
    """Time y first reaches ``level`` (y rising from below), linearly interpolated; nan if never."""
    above = np.nonzero(y >= level)[0]
    if above.size == 0:
        return math.nan
    i = above[0]
    if i == 0:
        return float(t[0])
    y0, y1 = y[i - 1], y[i]
    return float(t[i - 1] + (level - y0) / (y1 - y0) * (t[i] - t[i - 1]))


def step_info(t: np.ndarray, y: np.ndarray, y0: float, y_final: float, t_step: float = 0.0) -> StepInfo:
    """Rise time 10-90 %, overshoot % and 2 % settling time of a step from y0 to the reference y_final.

    Times are measured from ``t_step``. The response is normalised so the step rises from 0 to 1;
    overshoot and settling are relative to the reference (not to the final measured value).
    """
    amp = y_final - y0
    if amp == 0:
        raise ValueError("expected a step of non-zero amplitude, but got 0")
    m = t >= t_step
    tt, yn = t[m], (y[m] - y0) / amp
    rise = _first_crossing(tt, yn, 0.9) - _first_crossing(tt, yn, 0.1)
    overshoot = max(0.0, float(yn.max()) - 1.0) * 100.0
    outside = np.nonzero(np.abs(yn - 1.0) > SETTLING_BAND)[0]
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == yn.size - 1:
        settling = math.nan  # never settled within the run
    else:
        settling = float(tt[outside[-1] + 1] - t_step)
    return StepInfo(rise, overshoot, settling)


@dataclass(frozen=True)
class SineFit:
    amplitude: float
    phase_rad: float
    offset: float


def fit_sine(t: np.ndarray, y: np.ndarray, frequency_hz: float) -> SineFit:
    """Least-squares fit of offset + A·sin(2πft + φ) at a known frequency."""
    w = 2.0 * math.pi * frequency_hz
    basis = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])
    (a, b, c), *_ = np.linalg.lstsq(basis, y, rcond=None)
    return SineFit(math.hypot(a, b), math.atan2(b, a), float(c))


def gain_and_phase_lag(t, y, ref, frequency_hz) -> tuple[float, float]:
    """Gain |Y|/|R| and phase lag arg(R) - arg(Y) in degrees, wrapped to (-180, 180]."""
    return gain_and_lag_of_fits(fit_sine(t, y, frequency_hz), fit_sine(t, ref, frequency_hz))


def gain_and_lag_of_fits(fy: SineFit, fr: SineFit) -> tuple[float, float]:
    """:func:`gain_and_phase_lag` from the two sine fits (a streamed pass has them block by block)."""
    if not fr.amplitude > 0:  # a reference of amplitude 0 (or -0.0) has neither gain nor phase
        return math.nan, math.nan
    lag = math.degrees(fr.phase_rad - fy.phase_rad)
    lag = (lag + 180.0) % 360.0 - 180.0
    if lag == -180.0:
        lag = 180.0
    return fy.amplitude / fr.amplitude, lag


def total_variation_per_s(t: np.ndarray, x: np.ndarray) -> float:
    """Sum of |Δx| over the run, divided by its duration (chattering of a command)."""
    duration = float(t[-1] - t[0])
    return float(np.abs(np.diff(x)).sum() / duration) if duration > 0 else math.nan


def hf_rms(x: np.ndarray, sample_rate_hz: float, cutoff_hz: float = HF_CUTOFF_HZ) -> float:
    """RMS of the part of x above ``cutoff_hz`` (mean removed), by Parseval on the real FFT."""
    n = x.size
    if n < 4:
        return math.nan
    spec = np.fft.rfft(x - x.mean())
    freqs = np.fft.rfftfreq(n, 1.0 / sample_rate_hz)
    power = np.abs(spec) ** 2
    weight = np.full(power.shape, 2.0)  # one-sided spectrum: double all but DC and Nyquist
    weight[0] = 1.0
    if n % 2 == 0:
        weight[-1] = 1.0
    hf = freqs > cutoff_hz
    return float(math.sqrt((weight[hf] * power[hf]).sum()) / n)


def sees_band(sample_rate_hz: float, cutoff_hz: float = HF_CUTOFF_HZ) -> bool:
    """Whether a rate's Nyquist frequency is above the cut-off. A telemetry rate is 1/median interval of
    times k/telemetry_hz, a few ulps off: 1 kHz read back as 1000.0000000001 Hz sees no band at all."""
    return sample_rate_hz / 2 > cutoff_hz * (1 + 1e-9)


def gap_crossings(delta_rad: np.ndarray, alpha_rad: float) -> int:
    """Transits of the backlash gap: changes of the contact side (delta > alpha vs delta < -alpha)."""
    side = np.where(delta_rad > alpha_rad, 1, np.where(delta_rad < -alpha_rad, -1, 0))
    contact = side[side != 0]
    return int(np.count_nonzero(np.diff(contact) != 0)) if contact.size > 1 else 0


def saturated_fraction(flag: np.ndarray) -> float:
    return float(np.mean(flag > SAT_TOLERANCE)) if flag.size else math.nan


TRACKING_SETTLE_S = 0.25  # tracking errors of multistep, triangle and chirp skip the first 0.25 s


def compute(
    signals: dict[str, np.ndarray],
    reference_kind: str,
    reference_params: dict[str, float],
    gear_ratio: float,
    alpha_rad: float,
    sample_rate_hz: float,
) -> Metrics:
    """All metrics from logged channels (names as sim_backend.engine.LOG_CHANNELS)."""
    t = signals["t_s"]
    if t.size < 2:
        raise ValueError(f"expected at least 2 samples to compute metrics, but got {t.size}")
    y = signals["theta_s_rad"]
    ref = signals["theta_s_ref_rad"]
    iq = signals["i_q_a"]
    u = np.hypot(signals["u_d_v"], signals["u_q_v"])
    duration = float(t[-1] - t[0]) if t.size > 1 else math.nan
    delta = signals["theta_rad"] - gear_ratio * y
    common = dict(
        peak_iq_a=float(np.max(np.abs(iq))),
        peak_voltage_v=float(np.max(u)),
        voltage_saturated_frac=saturated_fraction(signals["voltage_saturated"]),
        current_saturated_frac=saturated_fraction(signals["current_saturated"]),
        chattering_a_per_s=total_variation_per_s(t, signals["i_q_ref_a"]),
        # a rate whose Nyquist frequency is not above the cut-off cannot see the band: n/a, not 0
        hf_current_rms_a=hf_rms(iq, sample_rate_hz) if sees_band(sample_rate_hz) else None,
        gap_crossings_per_s=gap_crossings(delta, alpha_rad) / duration,
    )
    if reference_kind == "step":
        t_step = reference_params.get("start_s", 0.0)
        y0 = reference_params.get("offset_rad", 0.0)
        target = y0 + reference_params["amplitude_rad"]
        # a step of amplitude 0 is a hold: it has no rise, overshoot or settling, but it has a steady state
        info = step_info(t, y, y0, target, t_step) if target != y0 else StepInfo(math.nan, math.nan, math.nan)
        hold = t >= t[-1] - HOLD_FRACTION * duration
        err = y[hold] - target
        return Metrics(
            rise_time_s=info.rise_time_s,
            overshoot_pct=info.overshoot_pct,
            settling_time_s=info.settling_time_s,
            steady_state_error_rad=float(err.mean()),
            limit_cycle_rad=float(np.ptp(y[hold]) / 2.0),
            **common,
        )
    if reference_kind == "sinusoid":
        f = reference_params["frequency_hz"]
        window = t >= t[0] + 1.0 / f  # skip the first period: the start transient
        if np.count_nonzero(window) < 8:
            window = np.ones_like(t, dtype=bool)
        err = y[window] - ref[window]
        gain, lag = gain_and_phase_lag(t[window], y[window], ref[window], f)
        return Metrics(
            rms_error_rad=float(np.sqrt(np.mean(err**2))),
            max_error_rad=float(np.max(np.abs(err))),
            gain=gain,
            phase_lag_deg=lag,
            **common,
        )
    if reference_kind in ("multistep", "triangle", "chirp"):
        window = t >= t[0] + min(TRACKING_SETTLE_S, 0.1 * duration)  # skip the start transient
        err = y[window] - ref[window]
        return Metrics(rms_error_rad=float(np.sqrt(np.mean(err**2))), max_error_rad=float(np.max(np.abs(err))), **common)
    raise ValueError(f"expected a reference kind step, sinusoid, multistep, triangle or chirp, but got '{reference_kind}'")
