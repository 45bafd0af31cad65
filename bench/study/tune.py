"""``bench tune``'s job: Optuna searches a study's parameters for the best objective under hard constraints.

The study's ``[tune]`` table (bench/study/tunespec.py) says what is minimised (a weighted sum of metrics
on named profiles), what must hold (metric bounds, a number or ``"baseline"``: no worse than every
baseline controller, and the profiles' own limits unless ``profile_limits = false``), the sampler (TPE
or CMA-ES) and the trials. Trials are asked in rounds as wide as the executor, each trial a batch of
``bench sim`` runs (one per profile), and every trial's runs go to the same kind of Parquet table as a
sweep's.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa

from profiles.model import Limit

from .errors import StudyError
from .limits import excess
from .model import Study
from .plan import Point
from .spec import ParamSpec
from .sweep import Tally, job_for
from .table import TableWriter, schema_for
from .tunespec import Constraint, TuneSpec

PENALTY = 1e6  # CMA-ES has no constraints: an infeasible trial scores this much worse, plus its violations


# --- evaluation

@dataclass
class Evaluated:
    """A trial's runs, per profile, and what they score."""

    number: int
    values: dict
    rows: dict[str, dict]  # profile -> row
    objective: float
    violations: list[float]  # > 0: violated

    @property
    def feasible(self) -> bool:
        return self.violation <= 0 and math.isfinite(self.objective)

    @property
    def violation(self) -> float:
        """Optuna's constraint value: the sum of the violations, or the smallest margin (<= 0) when feasible."""
        over = [v for v in self.violations if v > 0]
        return sum(over) if over else max(self.violations, default=0.0)


def _metric(row: dict, metric: str, absolute: bool = False) -> float | None:
    if row.get("error") is not None:
        return None
    v = row.get(f"metric.{metric}")
    return None if v is None else (abs(v) if absolute else v)


def objective_of(spec: TuneSpec, rows: dict[str, dict]) -> float:
    total = 0.0
    for term in spec.objective:
        profiles = [term.profile] if term.profile else list(rows)
        values = [_metric(rows[p], term.metric, term.abs) for p in profiles]
        if term.profile and values[0] is None:
            return math.inf  # the metric is missing where it was asked for: not a usable trial
        total += term.weight * sum(v for v in values if v is not None)
    return total


def violations_of(spec: TuneSpec, rows: dict[str, dict], baselines: dict[str, dict[str, dict]],
                  profiles: dict) -> list[float]:
    out = []
    for c in spec.constraints:
        for prof in [c.profile] if c.profile else list(rows):
            v = _metric(rows[prof], c.metric, c.abs)
            if v is None:
                if c.profile:
                    out.append(1.0)  # a constrained metric that is missing cannot be shown to hold
                continue
            out.append(excess(v, Limit(_bound(c.min, c, prof, baselines, min), _bound(c.max, c, prof, baselines, max))))
    if spec.profile_limits:
        for prof, row in rows.items():
            if row.get("error") is not None:
                out.append(1.0)
                continue
            for metric, lim in profiles[prof].limits.items():
                v = row.get(f"metric.{metric}")
                if v is not None:
                    out.append(excess(v, lim))
    return out


def _bound(b, c: Constraint, prof: str, baselines: dict, pick: Callable) -> float | None:
    """A number, or for "baseline" the value every baseline reaches (the smallest for a max, largest for a min)."""
    if b != "baseline":
        return b
    values = [_metric(rows[prof], c.metric, c.abs) for rows in baselines.values()]
    values = [v for v in values if v is not None]
    if not values:
        raise StudyError(f"constraint on {c.metric} ({prof}) refers to the baseline, which has no value for it")
    # the tightest: below every baseline for a max (their smallest), above every one for a min (their largest)
    return (min if pick is max else max)(values)


# --- the search

@dataclass
class TuneResult:
    baselines: dict[str, dict[str, dict]]  # baseline name -> profile -> row
    trials: list[Evaluated] = field(default_factory=list)

    @property
    def best(self) -> Evaluated | None:
        feasible = [t for t in self.trials if t.feasible]
        return min(feasible, key=lambda t: t.objective) if feasible else None


def _suggest(trial, spec: ParamSpec, nominal):
    if spec.kind == "values":
        return trial.suggest_categorical(spec.name, list(spec.values))
    low, high = spec.bounds(nominal)
    return trial.suggest_float(spec.name, low, high, log=spec.log)


def _sampler(spec: TuneSpec, seed: int):
    import optuna

    if spec.sampler == "cmaes":
        return optuna.samplers.CmaEsSampler(seed=seed, warn_independent_sampling=False)
    return optuna.samplers.TPESampler(seed=seed, constant_liar=True)  # reads the trials' constraints


def _open_search(optuna, study: Study, spec: TuneSpec):
    """The Optuna study, new or (in a storage) loaded; a storage URL that cannot be opened is a StudyError."""
    from sqlalchemy.exc import SQLAlchemyError  # optuna's own storage layer

    try:
        return optuna.create_study(direction="minimize", sampler=_sampler(spec, study.seed), storage=spec.storage,
                                   study_name=study.name, load_if_exists=spec.storage is not None)
    except (SQLAlchemyError, ValueError, OSError) as err:
        reason = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise StudyError(f"cannot open the Optuna storage '{spec.storage}': {reason}; give a URL such as "
                         f"sqlite:///tune.db in a writable folder") from err


def run_tune(study: Study, spec: TuneSpec, out: Path, executor, force: bool = False, resume: bool = False,
             on_progress: Callable[[Tally], None] = lambda t: None) -> TuneResult:
    """Run ``spec.trials`` more trials; with ``resume`` (and a storage) the search and the table go on."""
    import optuna

    if resume and spec.storage is None:
        raise StudyError(f"{study.path}: --resume continues a search kept in an Optuna storage: give --storage "
                         f"(or 'tune.storage'); without one a new search would start at trial 0")

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    extra = [("trial", pa.int64()), ("baseline", pa.string()), ("objective", pa.float64()), ("feasible", pa.bool_())]
    baseline_values = {k: v for b in spec.baselines for k, v in b.values.items()}
    ostudy = _open_search(optuna, study, spec)  # before the table: a storage that cannot be had leaves nothing
    writer = TableWriter(out, schema_for(study, "tune", extra, baseline_values), resume=resume, force=force)
    ctrl = spec.controller
    profiles = list(study.profiles)
    first_profile = study.profiles[profiles[0]]
    nominal = {s.name: study.nominal(s.name, first_profile) for s in study.parameters}
    result = TuneResult({})
    tally = Tally(spec.trials * len(profiles) + len(spec.baselines) * len(profiles))
    job = job_for(study)
    try:
        with executor:
            base_batches = [[Point(f"baseline/{b.name}/{p}", -1, p, b.controller, b.values) for p in profiles]
                            for b in spec.baselines]
            for b, rows in zip(spec.baselines, _ordered(executor, job, base_batches)):
                for r in rows:
                    r["baseline"] = b.name
                tally.add(writer.add(rows))
                result.baselines[b.name] = {r["profile"]: r for r in rows}
            on_progress(tally)
            asked = 0
            while asked < spec.trials:
                wave = min(executor.workers, spec.trials - asked)
                trials = [ostudy.ask() for _ in range(wave)]
                asked += wave
                points = []
                for t in trials:
                    values = {s.name: _suggest(t, s, nominal[s.name]) for s in study.parameters}
                    points.append([Point(f"{t.number:06d}/{p}/{ctrl}", t.number, p, ctrl, values) for p in profiles])
                for t, batch, rows in zip(trials, points, _ordered(executor, job, points)):
                    ev = _evaluate(spec, study, t.number, batch[0].values, rows, result.baselines)
                    for r in rows:
                        r.update(trial=t.number, objective=ev.objective, feasible=ev.feasible)
                    tally.add(writer.add(rows))
                    result.trials.append(ev)
                    if spec.sampler == "tpe":  # CMA-ES cannot use constraints: it sees the penalty instead
                        t.set_constraint("violation", ev.violation)
                    value = ev.objective if spec.sampler == "tpe" or ev.feasible else \
                        PENALTY * (1 + sum(max(0.0, v) for v in ev.violations))
                    ostudy.tell(t, value if math.isfinite(value) else PENALTY * 10)
                on_progress(tally)
    finally:
        writer.close()
    return result


def _ordered(executor, job, batches: list[list[Point]]) -> list[list[dict]]:
    """Each batch's rows, in the order of the batches (the executor yields them as they finish)."""
    by_first = {}
    for rows in executor.run(job, batches):
        by_first[rows[0]["point_id"]] = rows
    return [by_first[b[0].point_id] for b in batches]


def _evaluate(spec: TuneSpec, study: Study, number: int, values: dict, rows: list[dict], baselines) -> Evaluated:
    by_profile = {r["profile"]: r for r in rows}
    return Evaluated(number, values, by_profile, objective_of(spec, by_profile),
                     violations_of(spec, by_profile, baselines, study.profiles))
