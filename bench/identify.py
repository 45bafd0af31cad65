"""``bench identify``: fit plant parameters to recorded runs by least squares on re-simulation residuals.

Output error, closed loop: each run is re-simulated (bench/resim.py) with the DSP's parameters as logged
and the candidate plant, and scipy's least_squares fits the plant to the residuals of the flap angle, the
gear deflection, i_q and the dq voltages, each scaled by its measured spread. The re-simulation uses ideal
sensors: quantisation inside the loop makes closed-loop trajectories jump at the LSB level, so a 1 %
parameter change would move the cost by less than those jumps (docs/VALIDATION.md has the measurement).
Positive parameters are fitted as log(p / p0), so steps and confidence intervals are relative.

A parameter whose 95 % interval is wider than NOT_IDENTIFIABLE of its value is not identifiable from these
runs: it is held at its start and the rest refitted, never fitted to noise. One is "identified" when its
interval plus the shift that the sensors' quantisation (left out of the fit) would cause stays within
WELL_IDENTIFIED of its value; between the two it is "poorly identified", reported, and not to be trusted.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from sim_backend.params import SimParams

from . import resim
from .errors import BenchError
from .rundata import RunData

DEFAULT_FIT = ("k_t_nm_per_rad", "alpha_rad", "j_motor_kgm2", "j_flap_kgm2", "b_motor_nms_per_rad",
               "b_flap_nms_per_rad", "r_ohm", "l_h")
FRICTION = "friction_coulomb_nm"
FRICTION_SCALE_NM = 0.01  # friction is fitted on a linear scale from 0 (it may be absent)
FIT_SIGNALS = ("theta_s_rad", "gap_rad", "i_q_a", "u_q_v", "u_d_v")
IDEAL_SENSORS = {"enc_motor_counts": 2.0**30, "enc_flap_counts": 2.0**30, "current_lsb_a": 1e-6}  # the finest allowed
JACOBIAN_STEP = 1e-3  # 0.1 % of each parameter (log coordinates); friction: 1e-5 N·m
WELL_IDENTIFIED = 0.10  # 95 % half-width below 10 % of the value
NOT_IDENTIFIABLE = 0.50
# What each parameter needs from the data, and the built-in profile that gives it.
NEEDS = {
    "k_t_nm_per_rad": "gear torque with acceleration: the identify chirp",
    "alpha_rad": "reversals under load, so the gear changes flank: the identify chirp or triangle against a damper",
    "j_motor_kgm2": "motor acceleration, above all inside the gap: the identify chirp",
    "j_flap_kgm2": "flap acceleration: the identify chirp or steps",
    "b_motor_nms_per_rad": "sustained motor speed: the triangle (slow constant-rate sweeps)",
    "b_flap_nms_per_rad": "sustained flap speed with little load: the triangle with a light damper",
    "r_ohm": "current at low speed: steps or a held position under load",
    "l_h": "current transients: steps, or the chirp's higher frequencies",
    FRICTION: "slow reversals: the triangle",
}


@dataclass(frozen=True)
class Estimate:
    name: str
    start: float
    value: float
    ci95: float | None  # half-width of the 95 % interval; None when not identifiable
    status: str  # "identified", "poorly identified" or "not identifiable"
    sensor_bias: float | None = None  # how far the sensors' quantisation, left out of the fit, moves it

    @property
    def relative_ci(self) -> float | None:
        if self.ci95 is None:
            return None
        return self.ci95 / abs(self.value) if self.value else math.inf


@dataclass
class Identification:
    runs: list[str]
    estimates: list[Estimate]
    rms_before: dict[str, dict[str, float]]  # run -> signal -> RMS residual / spread
    rms_after: dict[str, dict[str, float]]
    evaluations: int
    wall_time_s: float
    notes: list[str] = field(default_factory=list)

    @property
    def fitted(self) -> dict[str, float]:
        """The values to hand back to bench sim, run and validate (identifiable ones only)."""
        return {e.name: e.value for e in self.estimates if e.status != "not identifiable"}

    def as_json(self) -> dict:
        return {"runs": self.runs, "evaluations": self.evaluations, "wall_time_s": self.wall_time_s,
                "parameters": {e.name: {"start": e.start, "value": e.value, "ci95": e.ci95,
                                        "relative_ci95": e.relative_ci, "sensor_bias": e.sensor_bias,
                                        "status": e.status,
                                        **({"needs": NEEDS.get(e.name, "")} if e.status != "identified" else {})}
                               for e in self.estimates},
                "rms_residual_over_spread": {"before": self.rms_before, "after": self.rms_after},
                "notes": self.notes}


class _Problem:
    """The stacked, scaled residuals of every run for a vector of transformed parameters."""

    def __init__(self, setups: list[resim.Setup], names: list[str], start: dict[str, float]):
        self.setups, self.names, self.start = setups, names, start
        self.scale = [{n: float(np.std(s.measured[n])) or 1.0 for n in FIT_SIGNALS} for s in setups]
        self.evaluations = 0
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    def values(self, x: np.ndarray) -> dict[str, float]:
        out = {}
        for name, xi in zip(self.names, x):
            out[name] = FRICTION_SCALE_NM * xi if name == FRICTION else self.start[name] * math.exp(xi)
        return out

    def x0(self) -> np.ndarray:
        return np.array([self.start[n] / FRICTION_SCALE_NM if n == FRICTION else 0.0 for n in self.names])

    def residuals(self, x: np.ndarray) -> np.ndarray:
        self.evaluations += 1
        plant = {**IDEAL_SENSORS, **self.values(x)}
        parts = []
        for s, scale in zip(self.setups, self.scale):
            try:
                sim = resim.simulate(s, plant)
            except Exception as err:  # a ParameterError: the step left the valid parameter set
                raise BenchError(f"the fit left the valid parameters ({err}); fit fewer parameters") from err
            n = math.sqrt(s.counters.size * len(FIT_SIGNALS) * len(self.setups))
            parts += [(sim[k] - s.measured[k]) / scale[k] / n for k in FIT_SIGNALS]
        return np.concatenate(parts)

    def cached(self, x: np.ndarray) -> np.ndarray:
        """residuals(x), remembering the last point: the Jacobian starts from it."""
        if self._last is None or not np.array_equal(self._last[0], x):
            self._last = (np.array(x, dtype=float), self.residuals(x))
        return self._last[1]

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """Forward differences with a fixed step of JACOBIAN_STEP in the fitted coordinates.

        Not scipy's relative step: near x = 0 (every parameter at its start) that is about 1e-8, so small
        that the ideal sensors' last bits and the loops' discrete decisions (a clamp, a conditional
        integrator) outweigh the parameter's effect.
        """
        f0 = self.cached(x)
        jac = np.empty((f0.size, x.size))
        for i in range(x.size):
            step = np.array(x, dtype=float)
            step[i] += JACOBIAN_STEP
            jac[:, i] = (self.residuals(step) - f0) / JACOBIAN_STEP
        return jac

    def quantisation_shift(self, x: np.ndarray, residuals: np.ndarray, jac: np.ndarray) -> np.ndarray:
        """The parameter shift (fitted coordinates) that the real sensors' quantisation would cause.

        The fit uses ideal sensors; the difference between the residuals with the real sensors and with
        ideal ones, both at the solution, is one model error of known size. Projected through the
        Jacobian it gives how far such an error moves each estimate: a parameter it moves by more than
        its own interval rests on effects smaller than the model's own error.
        """
        plant = self.values(x)
        parts = []
        for s, scale in zip(self.setups, self.scale):
            sim = resim.simulate(s, plant)
            n = math.sqrt(s.counters.size * len(FIT_SIGNALS) * len(self.setups))
            parts += [(sim[k] - s.measured[k]) / scale[k] / n for k in FIT_SIGNALS]
        return np.linalg.lstsq(jac, np.concatenate(parts) - residuals, rcond=None)[0]

    def rms(self, plant: dict[str, float]) -> list[dict[str, float]]:
        out = []
        for s, scale in zip(self.setups, self.scale):
            sim = resim.simulate(s, plant)
            out.append({k: float(np.sqrt(np.mean((sim[k] - s.measured[k]) ** 2)) / scale[k]) for k in FIT_SIGNALS})
        return out


def _check_names(names: list[str]) -> None:
    known = {f for f, *_ in SimParams.describe()}
    for name in names:
        if name not in known:
            raise BenchError(f"cannot fit '{name}': not a parameter; plant parameters: {', '.join(DEFAULT_FIT)}, {FRICTION}")
        if name not in NEEDS:
            raise BenchError(f"cannot fit '{name}': bench identify fits plant parameters: {', '.join(NEEDS)}")
    if len(set(names)) != len(names):
        raise BenchError("each parameter may be named once in --fit")


def _fit(problem: _Problem):
    from scipy.optimize import least_squares

    # bounds keep every step a valid plant (factor 5 either way; friction 0 .. 1 N·m)
    lo = np.array([0.0 if n == FRICTION else -math.log(5.0) for n in problem.names])
    hi = np.array([1.0 / FRICTION_SCALE_NM if n == FRICTION else math.log(5.0) for n in problem.names])
    x0 = np.clip(problem.x0(), lo, hi)
    return least_squares(problem.cached, x0, jac=problem.jacobian, bounds=(lo, hi), method="trf", x_scale=1.0)


def _correlation_factor(residuals: np.ndarray, segments: int) -> float:
    """How many residuals one independent one is worth: 1 + 2·Σ autocorrelation (to its first zero), per
    segment (a signal of a run), the largest. Closed-loop residuals are far from white; without this the
    Jacobian's intervals would claim a precision the data do not have."""
    worst = 1.0
    for part in np.array_split(residuals, segments):
        r = part - part.mean()
        denom = float(r @ r)
        if denom == 0.0 or r.size < 4:
            continue
        spectrum = np.fft.rfft(r, 2 * r.size)
        acf = np.fft.irfft(spectrum * np.conj(spectrum))[: r.size] / denom
        below = np.flatnonzero(acf <= 0.0)
        stop = int(below[0]) if below.size else r.size
        worst = max(worst, 1.0 + 2.0 * float(acf[1:stop].sum()))
    return worst


def _intervals(res, n_params: int, segments: int) -> np.ndarray:
    """95 % half-widths in the fitted coordinates, from the Jacobian (residuals taken as white: optimistic).

    The residuals are scaled by 1/sqrt(M) (M of them), so s² = 2·cost/dof already is their variance in the
    Jacobian's own scale: cov = s²·(JᵀJ)⁻¹, with s² inflated by the residuals' correlation factor.
    """
    dof = max(1, res.fun.size - n_params)
    s2 = 2.0 * res.cost / dof * _correlation_factor(res.fun, segments)
    # cov = s²·V·diag(1/σ²)·Vᵀ; a direction the data do not see (σ ≈ 0: a parameter with no effect) gives
    # its parameters an infinite variance, not the zero a pseudo-inverse would report
    _, sv, vt = np.linalg.svd(res.jac, full_matrices=False)
    blind = sv <= 1e-9 * max(float(sv.max(initial=0.0)), 1e-300)
    weights = vt.T**2
    inv_sv2 = np.where(blind, 0.0, 1.0 / np.where(blind, 1.0, sv) ** 2)
    var = s2 * (weights @ inv_sv2)
    var[(weights[:, blind] > 1e-12).any(axis=1)] = np.inf
    return 1.96 * np.sqrt(var)


def identify(runs: list[RunData], names: list[str] | None = None, start: dict[str, float] | None = None) -> Identification:
    names = list(names or DEFAULT_FIT)
    _check_names(names)
    if not runs:
        raise BenchError("expected at least one run log to identify from")
    t0 = time.perf_counter()
    setups = [resim.setup(run) for run in runs]
    base = setups[0].dsp
    start_values = {n: float(getattr(base, n)) for n in names}
    start_values.update(start or {})
    if FRICTION in start_values:
        start_values[FRICTION] = max(start_values[FRICTION], 0.0)
    problem = _Problem(setups, names, start_values)
    before = problem.rms({**IDEAL_SENSORS, **problem.values(problem.x0())})
    held: list[str] = []
    active = list(names)
    while True:
        problem = _Problem(setups, active, start_values)
        res = _fit(problem)
        half = _intervals(res, len(active), len(setups) * len(FIT_SIGNALS))
        values = problem.values(res.x)
        relative = [h * (FRICTION_SCALE_NM / max(values[n], 1e-12) if n == FRICTION else 1.0)
                    for n, h in zip(active, half)]  # log coordinates: the half-width is already relative
        worst = int(np.argmax(relative))
        if relative[worst] <= NOT_IDENTIFIABLE or len(active) == 1:
            break
        held.append(active.pop(worst))  # the least identifiable first; refit the rest without it
    shift = problem.quantisation_shift(res.x, res.fun, res.jac)
    evaluations = problem.evaluations
    estimates = []
    for n in names:
        if n in held or (n in active and relative[active.index(n)] > NOT_IDENTIFIABLE):
            estimates.append(Estimate(n, start_values[n], start_values[n], None, "not identifiable"))
            continue
        i = active.index(n)
        value = values[n]
        bias = abs(shift[i]) * (FRICTION_SCALE_NM / max(value, 1e-12) if n == FRICTION else 1.0)
        good = relative[i] + bias <= WELL_IDENTIFIED
        estimates.append(Estimate(n, start_values[n], value, relative[i] * abs(value),
                                  "identified" if good else "poorly identified", bias * abs(value)))
    fitted = {e.name: e.value for e in estimates if e.status != "not identifiable"}
    after = problem.rms({**IDEAL_SENSORS, **start_values, **fitted})
    labels = [str(run.path) for run in runs]
    notes = [f"{e.name} is not identifiable from these runs (held at {e.start:g}); it needs {NEEDS[e.name]}"
             for e in estimates if e.status == "not identifiable"]
    for s in setups:
        if s.assumed:
            notes.append(f"a log lacks the readback of {', '.join(s.assumed)}: defaults were used")
    return Identification(labels, estimates, dict(zip(labels, before)), dict(zip(labels, after)), evaluations,
                          time.perf_counter() - t0, notes)


def write_toml(result: Identification, path, software: str = "") -> None:
    """The identified values as a parameter file: ``[set]`` name = value, with the intervals as comments."""
    lines = [f"# Plant parameters identified by bench identify {software}".rstrip(),
             "# from: " + ", ".join(result.runs),
             "# Use: bench sim PROFILE --params FILE, bench run PROFILE --params FILE, bench validate RUN --params FILE",
             "", "[set]"]
    for e in result.estimates:
        if e.status == "not identifiable":
            lines.append(f"# {e.name}: not identifiable from these runs (needs {NEEDS[e.name]})")
            continue
        lines.append(f"{e.name} = {e.value!r}  # ± {e.ci95:.3g} (95 %), {e.status}; start {e.start:g}")
    from .outfiles import write_text

    write_text(path, "\n".join(lines) + "\n", "--out")  # whole or absent: a full disk leaves no half a file
