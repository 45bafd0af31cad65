"""A run's metrics judged against its profile's limits: what bench sim, bench run, replay and reports share.

Nothing here simulates: a hardware run judges its recorded telemetry with these, without the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass

from profiles.model import Limit, Profile

from .metrics import Metrics, compute


@dataclass(frozen=True)
class Verdict:
    metric: str
    value: float | None
    limit: Limit
    passed: bool | None  # None: the metric does not apply


def verdicts_json(verdicts: list[Verdict]) -> dict:
    return {v.metric: {"min": v.limit.min, "max": v.limit.max, "abs": v.limit.abs, "value": v.value, "passed": v.passed}
            for v in verdicts}


def judge(metrics: Metrics, limits: dict[str, Limit]) -> list[Verdict]:
    values = metrics.as_dict()
    return [Verdict(name, values[name], lim, lim.check(values[name])) for name, lim in limits.items()]


def metrics_for_signals(profile: Profile, signals: dict, gear_ratio: float, alpha_rad: float,
                        sample_rate_hz: float) -> Metrics:
    """The metrics of logged signals (a simulation's log, or telemetry read back from a run's MCAP)."""
    return compute(signals, profile.reference.kind, profile.reference.params, gear_ratio, alpha_rad, sample_rate_hz)
