"""The envelope check: will a profile stay within what the actuator can do and the bench allows?

Before anything moves, the reference is evaluated on a fine time grid and pushed through a rigid
model of the drive (the backlash closed, the current loop ideal): motor speed from the flap rate,
torque from inertia, friction and the load schedule, current through the torque constant, and the
voltage the inverter must supply (back-EMF, resistive and inductive drops). Each limit broken is a
:class:`Violation` naming the limit, the predicted value and the largest amplitude, at the
profile's frequency, that would fit. Step-like references have no finite rate: their transients
are bounded by the controller's own limits, so only their travel and holding torque are predicted.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the profile model loads when a profile is checked, not with BenchLimits (bench/config.py)
    from .model import Profile


@dataclass(frozen=True)
class Actuator:
    """The drive as the envelope sees it (plain numbers; the bench builds it from its parameters)."""

    gear_ratio: float
    torque_constant_nm_per_a: float  # K_t = 1.5 p phi_f
    back_emf_v_s_per_rad: float  # p phi_f: volts per motor rad/s
    pole_pairs: float
    r_ohm: float
    l_h: float
    v_max_v: float  # what the inverter can apply: V_dc / sqrt(3)
    i_max_a: float  # the drive's current limit
    j_motor_side_kgm2: float  # J + J_s / eta^2
    b_motor_side_nms_per_rad: float  # B + B_s / eta^2


@dataclass(frozen=True)
class BenchLimits:
    travel_rad: float = 1.2  # soft limit on |theta_s|
    current_a: float = 15.0  # |i_q|
    load_torque_nm: float = 200.0  # |load-simulator torque|


@dataclass(frozen=True)
class Prediction:
    peak_travel_rad: float
    peak_flap_speed_rad_s: float
    peak_motor_speed_rad_s: float
    peak_current_a: float
    peak_voltage_v: float
    peak_load_torque_nm: float


@dataclass(frozen=True)
class Violation:
    limit: str  # "travel", "voltage", "current", "load_torque"
    predicted: float
    allowed: float
    unit: str
    largest_amplitude_rad: float | None
    frequency_hz: float | None

    def message(self) -> str:
        text = f"{self.limit} limit: predicted {self.predicted:.3g} {self.unit}, allowed {self.allowed:.3g} {self.unit}"
        if self.largest_amplitude_rad is None:
            return text + "; no amplitude fits (the load alone exceeds it)"
        at = f" at {self.frequency_hz:g} Hz" if self.frequency_hz else ""
        return text + f"; the largest amplitude that fits{at} is {self.largest_amplitude_rad:.3g} rad"


STEP_LIKE = ("step", "multistep")


MAX_GRID_POINTS = 1_000_000  # the whole run on the fine grid up to here; beyond, the windows below
WINDOW_POINTS = 100_000
SAMPLES_PER_PERIOD = 200


def grid(profile: Profile) -> tuple[np.ndarray, bool]:
    """The instants the envelope is evaluated at, and whether they are windows rather than the whole run.

    A short profile is evaluated on a grid of 1/(200 f) over the whole run. A long one (a 1000 Hz
    sinusoid for a day would be 1.7e10 points) is evaluated only where its peaks can be: the first
    two periods of a periodic reference, both ends of a chirp's sweep (its rate and acceleration
    grow with the frequency), each level of a staircase, the step; so the cost is bounded.
    """
    p = profile.reference.params
    f = max(p.get("frequency_hz", 0.0), p.get("f1_hz", 0.0), p.get("f0_hz", 0.0), 1.0)
    dt = min(1e-3, 1.0 / (SAMPLES_PER_PERIOD * f))
    duration = profile.duration_s
    if duration / dt < MAX_GRID_POINTS:
        return np.arange(0.0, duration + dt / 2, dt), False
    pieces = [_window(duration, a, b, period) for a, b, period in _windows(profile)]
    return np.unique(np.concatenate(pieces)), True


def _windows(profile: Profile) -> list[tuple[float, float, float]]:
    """(start, end, period there) of each stretch where the reference can peak."""
    from .kinds import MULTISTEP_LEVELS

    p, kind, end = profile.reference.params, profile.reference.kind, profile.duration_s
    edge = 0.01  # s around an instant where a step-like reference jumps
    if kind == "step":
        return [(0.0, edge, edge), (p["start_s"] - edge, p["start_s"] + edge, edge), (end - edge, end, edge)]
    if kind == "multistep":
        d = p["dwell_s"]
        return [(k * d, k * d + edge, edge) for k in range(len(MULTISTEP_LEVELS))] + [(end - edge, end, edge)]
    if kind in ("sinusoid", "triangle"):
        period = 1.0 / p["frequency_hz"]
        return [(0.0, 2 * period, period)]
    f0, f1, sweep = p["f0_hz"], p["f1_hz"], p["sweep_s"]
    t_end = min(sweep, end)
    f_end = f0 + (f1 - f0) * t_end / sweep
    return [(0.0, 2 / f0, 1 / f0), (t_end - 2 / f_end, t_end + 2 / f1, 1 / max(f_end, f1)),
            (end - 2 / f1, end, 1 / f1)]


def _window(duration: float, start: float, stop: float, period: float) -> np.ndarray:
    start, stop = max(0.0, start), min(duration, stop)
    dt = max(min(1e-3, period / SAMPLES_PER_PERIOD), (stop - start) / WINDOW_POINTS)
    return np.arange(start, stop + dt / 2, dt) if stop > start else np.array([start])


def predict(profile: Profile, actuator: Actuator) -> Prediction:
    # numpy, not the device's compiled waveforms: a check sets up no numba in the bench
    from . import traces

    t, windowed = grid(profile)
    kind, ref_p = profile.reference_code()
    ref = traces.reference_trace(kind, ref_p, t)
    load_kind, load_p = profile.load_code()
    if windowed and profile.load.kind == "sinusoid":
        # the windows follow the reference, not the load's own clock: take the load at both its extremes
        lp = profile.load.params
        return _worst(*(_predict(t, ref, np.full(t.shape, lp["offset_nm"] + s * abs(lp["amplitude_nm"])), actuator)
                        for s in (1.0, -1.0)))
    return _predict(t, ref, traces.load_trace(load_kind, load_p, t, ref[:, 0], ref[:, 1]), actuator)


def _worst(a: Prediction, b: Prediction) -> Prediction:
    return Prediction(*(max(x, y) for x, y in zip(dataclasses.astuple(a), dataclasses.astuple(b))))


def _predict(t: np.ndarray, ref: np.ndarray, torque_load: np.ndarray, actuator: Actuator) -> Prediction:
    a = actuator
    omega_s, accel_s = ref[:, 1], ref[:, 2]
    omega_m = a.gear_ratio * omega_s
    torque_m = a.j_motor_side_kgm2 * a.gear_ratio * accel_s + a.b_motor_side_nms_per_rad * omega_m + torque_load / a.gear_ratio
    i_q = torque_m / a.torque_constant_nm_per_a
    u_q = a.r_ohm * i_q + a.back_emf_v_s_per_rad * omega_m
    u_d = -a.pole_pairs * omega_m * a.l_h * i_q
    return Prediction(
        peak_travel_rad=float(np.max(np.abs(ref[:, 0]))),
        peak_flap_speed_rad_s=float(np.max(np.abs(omega_s))),
        peak_motor_speed_rad_s=float(np.max(np.abs(omega_m))),
        peak_current_a=float(np.max(np.abs(i_q))),
        peak_voltage_v=float(np.max(np.hypot(u_q, u_d))),
        peak_load_torque_nm=float(np.max(np.abs(torque_load))),
    )


def _broken(pred: Prediction, actuator: Actuator, limits: BenchLimits) -> list[tuple[str, float, float, str]]:
    checks = [
        ("travel", pred.peak_travel_rad, limits.travel_rad, "rad"),
        ("voltage", pred.peak_voltage_v, actuator.v_max_v, "V"),
        ("current", pred.peak_current_a, min(actuator.i_max_a, limits.current_a), "A"),
        ("load_torque", pred.peak_load_torque_nm, limits.load_torque_nm, "N·m"),
    ]
    return [c for c in checks if c[1] > c[2]]


def _scaled(profile: Profile, k: float) -> Profile:
    params = dict(profile.reference.params)
    params["amplitude_rad"] = params["amplitude_rad"] * k
    return dataclasses.replace(profile, reference=dataclasses.replace(profile.reference, params=params))


def largest_amplitude(profile: Profile, actuator: Actuator, limits: BenchLimits) -> float | None:
    """The largest |amplitude_rad| (same frequency, offset and load) that breaks no limit; None if none does."""
    amplitude = profile.reference.params["amplitude_rad"]
    if _broken(predict(_scaled(profile, 0.0), actuator), actuator, limits):
        return None
    lo, hi = 0.0, 1.0
    for _ in range(30):  # bisection to 1e-9 of the profile's amplitude
        mid = 0.5 * (lo + hi)
        if _broken(predict(_scaled(profile, mid), actuator), actuator, limits):
            hi = mid
        else:
            lo = mid
    return abs(amplitude) * lo


def check(profile: Profile, actuator: Actuator, limits: BenchLimits) -> tuple[Prediction, list[Violation]]:
    pred = predict(profile, actuator)
    broken = _broken(pred, actuator, limits)
    if not broken:
        return pred, []
    largest = largest_amplitude(profile, actuator, limits)
    p = profile.reference.params
    freq = p.get("frequency_hz") or p.get("f1_hz")
    if profile.reference.kind in STEP_LIKE:
        freq = None
    return pred, [Violation(name, value, allowed, unit, largest, freq) for name, value, allowed, unit in broken]


def describe(pred: Prediction) -> dict[str, float]:
    return {k: (v if math.isfinite(v) else None) for k, v in dataclasses.asdict(pred).items()}
