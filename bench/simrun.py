"""``bench sim``'s job without the CLI: run a profile on the simulation core and judge its metrics (bench/judge.py)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from profiles.model import Profile
from sim_backend.engine import N_LOG, Scenario, SimResult, Simulation
from sim_backend.errors import ParameterError
from sim_backend.load_step import check_load_step
from sim_backend.params import SimParams

from .judge import Verdict, judge, metrics_for_signals, verdicts_json
from .metrics import Metrics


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


def scenario_for(profile: Profile) -> Scenario:
    """The profile as the devices hold it once uploaded: kind codes and float32 parameters."""
    rk, rp = profile.reference_code()
    lk, lp = profile.load_code()
    return Scenario(rk, rp.astype(np.float32).astype(float), lk, lp.astype(np.float32).astype(float))


def metrics_for(profile: Profile, result: SimResult) -> Metrics:
    p = result.params
    return metrics_for_signals(profile, result.data, p.gear_ratio, p.alpha_rad, result.sample_rate_hz)


DEFAULT_SAMPLE_RATE_HZ = 1000.0  # the bench's telemetry rate: bench sim and bench run log alike


def log_every_for(params: SimParams, sample_rate_hz: float) -> int:
    """Current-loop periods per logged sample; the rate must divide the current-loop rate."""
    ratio = params.current_loop_hz / sample_rate_hz if 0 < sample_rate_hz < math.inf else math.nan
    if not math.isfinite(ratio) or abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ParameterError(
            f"expected a sample rate that divides current_loop_hz {params.current_loop_hz:g}"
            f" (e.g. 1000, or {params.current_loop_hz:g} itself), but got {sample_rate_hz:g}"
        )
    return int(round(ratio))


# What one `bench sim` may cost: the log it holds in memory and the plant steps it computes.
MAX_LOG_BYTES = 10**9
# counted as periods x substeps: an upper bound since issue 14's kernel takes 2 long steps where the gear
# keeps contact; at the 88 ns per short step measured before it, 10**10 was about a quarter of an hour
MAX_RK4_STEPS = 10**10
ANNOUNCE_RK4_STEPS = 10**8  # about ten seconds: worth a line saying what is coming


@dataclass(frozen=True)
class SimCost:
    periods: int
    rk4_steps: int
    samples: int
    log_bytes: int

    def describe(self) -> str:
        return (f"{self.rk4_steps:.3g} plant steps and {self.samples:.3g} logged samples"
                f" ({self.log_bytes / 1e6:.3g} MB)")


def cost_of(profile: Profile, params: SimParams, sample_rate_hz: float) -> SimCost:
    log_every = log_every_for(params, sample_rate_hz)
    periods = int(round(profile.duration_s * params.current_loop_hz))
    samples = -(-periods // log_every)
    return SimCost(periods, periods * int(params.substeps), samples, samples * N_LOG * 8)


def check_cost(cost: SimCost) -> None:
    """Refuse, with what to change, a simulation whose memory or compute is beyond the bounds above."""
    if cost.samples < 2:  # nothing to judge: a run without samples must not pass
        raise ParameterError(
            f"this simulation would log {cost.samples} sample(s), and the metrics need at least 2;"
            " raise --duration or --sample-rate-hz"
        )
    if cost.log_bytes > MAX_LOG_BYTES:
        raise ParameterError(
            f"this simulation would hold {cost.log_bytes / 1e9:.3g} GB of logged samples, more than the"
            f" {MAX_LOG_BYTES / 1e9:.3g} GB bound; lower --duration or --sample-rate-hz"
        )
    if cost.rk4_steps > MAX_RK4_STEPS:
        raise ParameterError(
            f"this simulation would take {cost.rk4_steps:.3g} plant steps, more than the {MAX_RK4_STEPS:.0e} bound;"
            " lower --duration, current_loop_hz or substeps"
        )


def run_profile(profile: Profile, params: SimParams, controller: str | None = None,
                sample_rate_hz: float = DEFAULT_SAMPLE_RATE_HZ,
                announce: Callable[[str], None] | None = None) -> SimOutcome:
    """Simulate and judge; ``announce`` hears one line first when the run will take a while."""
    controller = controller or profile.controller
    cost = cost_of(profile, params, sample_rate_hz)
    check_cost(cost)
    check_load_step(profile, params)
    if announce is not None and cost.rk4_steps >= ANNOUNCE_RK4_STEPS:
        announce(f"simulating {profile.duration_s:g} s: {cost.describe()}")
    sim = Simulation(params, controller, scenario_for(profile), log_every=log_every_for(params, sample_rate_hz))
    start = time.perf_counter()
    result = sim.run(profile.duration_s)
    wall = time.perf_counter() - start
    metrics = metrics_for(profile, result)
    return SimOutcome(profile, controller, result, metrics, judge(metrics, profile.limits), wall)
