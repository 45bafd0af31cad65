"""``bench sim``'s job without the CLI: run a profile on the simulation core and judge its metrics."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from profiles.model import Limit, Profile
from sim_backend.engine import Scenario, SimResult, Simulation
from sim_backend.params import SimParams

from .metrics import Metrics, compute


@dataclass(frozen=True)
class Verdict:
    metric: str
    value: float | None
    limit: Limit
    passed: bool | None  # None: the metric does not apply


@dataclass(frozen=True)
class SimOutcome:
    profile: Profile
    controller: str
    result: SimResult
    metrics: Metrics
    verdicts: list[Verdict]
    wall_time_s: float

    @property
    def passed(self) -> bool:
        return all(v.passed is not False for v in self.verdicts)

    def as_json(self) -> dict:
        return {
            "profile": self.profile.name,
            "controller": self.controller,
            "sim_time_s": self.profile.duration_s,
            "wall_time_s": self.wall_time_s,
            "metrics": self.metrics.as_dict(),
            "limits": verdicts_json(self.verdicts),
            "passed": self.passed,
        }


def verdicts_json(verdicts: list[Verdict]) -> dict:
    return {v.metric: {"min": v.limit.min, "max": v.limit.max, "abs": v.limit.abs, "value": v.value, "passed": v.passed}
            for v in verdicts}


def judge(metrics: Metrics, limits: dict[str, Limit]) -> list[Verdict]:
    values = metrics.as_dict()
    return [Verdict(name, values[name], lim, lim.check(values[name])) for name, lim in limits.items()]


def scenario_for(profile: Profile) -> Scenario:
    """The profile as the devices hold it once uploaded: kind codes and float32 parameters."""
    rk, rp = profile.reference_code()
    lk, lp = profile.load_code()
    return Scenario(rk, rp.astype(np.float32).astype(float), lk, lp.astype(np.float32).astype(float))


def metrics_for(profile: Profile, result: SimResult) -> Metrics:
    p = result.params
    return metrics_for_signals(profile, result.data, p.gear_ratio, p.alpha_rad, result.sample_rate_hz)


def metrics_for_signals(profile: Profile, signals: dict, gear_ratio: float, alpha_rad: float,
                        sample_rate_hz: float) -> Metrics:
    """The metrics of logged signals (a simulation's log, or telemetry read back from a run's MCAP)."""
    return compute(signals, profile.reference.kind, profile.reference.params, gear_ratio, alpha_rad, sample_rate_hz)


DEFAULT_SAMPLE_RATE_HZ = 1000.0  # the bench's telemetry rate: bench sim and bench run log alike


def log_every_for(params: SimParams, sample_rate_hz: float) -> int:
    """Current-loop periods per logged sample; the rate must divide the current-loop rate."""
    ratio = params.current_loop_hz / sample_rate_hz
    if sample_rate_hz <= 0 or abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        from sim_backend.errors import ParameterError

        raise ParameterError(
            f"expected a sample rate that divides current_loop_hz {params.current_loop_hz:g}, but got {sample_rate_hz:g}"
        )
    return int(round(ratio))


def run_profile(profile: Profile, params: SimParams, controller: str | None = None,
                sample_rate_hz: float = DEFAULT_SAMPLE_RATE_HZ) -> SimOutcome:
    controller = controller or profile.controller
    sim = Simulation(params, controller, scenario_for(profile), log_every=log_every_for(params, sample_rate_hz))
    start = time.perf_counter()
    result = sim.run(profile.duration_s)
    wall = time.perf_counter() - start
    metrics = metrics_for(profile, result)
    return SimOutcome(profile, controller, result, metrics, judge(metrics, profile.limits), wall)
