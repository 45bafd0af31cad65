"""A study's ``[tune]`` table: the objective, the hard constraints, the baselines, the sampler; checked on load.

Every error names the key (``tune.constraints[1].max``) and what it expects, before any trial runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from profiles.model import CONTROLLERS, METRIC_NAMES

from .errors import StudyError
from .model import Study, is_profile_field
from .plan import check_point

SAMPLERS = ("tpe", "cmaes")
_KEYS = ("trials", "sampler", "objective", "constraints", "baseline", "profile_limits", "storage")


@dataclass(frozen=True)
class Term:
    metric: str
    profile: str | None  # None: every profile where the metric applies
    weight: float = 1.0
    abs: bool = False


@dataclass(frozen=True)
class Constraint:
    metric: str
    profile: str | None
    min: float | str | None = None  # a number or "baseline"
    max: float | str | None = None
    abs: bool = False


@dataclass(frozen=True)
class Baseline:
    name: str
    controller: str
    values: dict  # --set values on top of the study's [set]


@dataclass(frozen=True)
class TuneSpec:
    trials: int
    sampler: str
    objective: tuple[Term, ...]
    constraints: tuple[Constraint, ...]
    baselines: tuple[Baseline, ...]
    profile_limits: bool
    storage: str | None
    controller: str


def parse(study: Study) -> TuneSpec:
    t = study.tune
    where = study.path
    if not t:
        raise StudyError(f"{where}: missing required table 'tune' (trials, objective, constraints)")
    bad = sorted(set(t) - set(_KEYS))
    if bad:
        raise StudyError(f"{where}: unknown key 'tune.{bad[0]}'; valid keys: {', '.join(_KEYS)}")
    trials = t.get("trials")
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise StudyError(f"{where}: key 'tune.trials' expects a whole number >= 1, but got {trials!r}")
    sampler = t.get("sampler", "tpe")
    if sampler not in SAMPLERS:
        raise StudyError(f"{where}: key 'tune.sampler' expects one of {', '.join(SAMPLERS)}, but got {sampler!r}")
    controllers = {c for cs in study.controllers.values() for c in cs}
    if len(controllers) != 1:
        raise StudyError(f"{where}: key 'controllers': a tune study tunes one controller, but got {sorted(controllers)}")
    terms = tuple(_term(study, i, x) for i, x in enumerate(_list(t, "objective", where)))
    if not terms:
        raise StudyError(f"{where}: key 'tune.objective' needs at least one {{ metric = ... }}")
    constraints = tuple(_constraint(study, i, x) for i, x in enumerate(_list(t, "constraints", where)))
    baselines = tuple(_baseline(study, i, x) for i, x in enumerate(_list(t, "baseline", where)))
    if any("baseline" in (c.min, c.max) for c in constraints) and not baselines:
        raise StudyError(f"{where}: a constraint refers to \"baseline\", but 'tune.baseline' names none")
    for spec in study.parameters:
        if is_profile_field(spec.name):
            raise StudyError(f"{where}: key '{spec.key}': tune searches controller and plant parameters, not profile fields")
        if spec.kind == "normal":
            raise StudyError(f"{where}: key '{spec.key}': tune searches a range or values, not a normal distribution")
    limits = t.get("profile_limits", True)
    if not isinstance(limits, bool):
        raise StudyError(f"{where}: key 'tune.profile_limits' expects true or false, but got {limits!r}")
    storage = t.get("storage")
    if storage is not None and not isinstance(storage, str):
        raise StudyError(f"{where}: key 'tune.storage' expects an Optuna storage URL, but got {storage!r}")
    return TuneSpec(trials, sampler, terms, constraints, baselines, limits, storage, controllers.pop())


def _list(t: dict, key: str, where) -> list[dict]:
    value = t.get(key, [])
    value = [value] if isinstance(value, dict) else value
    if not isinstance(value, list) or not all(isinstance(x, dict) for x in value):
        raise StudyError(f"{where}: key 'tune.{key}' expects a list of tables, but got {value!r}")
    return value


def _metric_and_profile(study: Study, key: str, x: dict, allowed: set[str]) -> tuple[str, str | None]:
    bad = sorted(set(x) - allowed)
    if bad:
        raise StudyError(f"{study.path}: unknown key '{key}.{bad[0]}'; valid keys: {', '.join(sorted(allowed))}")
    metric, profile = x.get("metric"), x.get("profile")
    if metric not in METRIC_NAMES:
        raise StudyError(f"{study.path}: key '{key}.metric' expects one of {', '.join(METRIC_NAMES)}, but got {metric!r}")
    if profile is not None and profile not in study.profiles:
        raise StudyError(f"{study.path}: key '{key}.profile' expects one of {', '.join(study.profiles)}, but got {profile!r}")
    return metric, profile


def _term(study: Study, i: int, x: dict) -> Term:
    key = f"tune.objective[{i}]"
    metric, profile = _metric_and_profile(study, key, x, {"metric", "profile", "weight", "abs"})
    weight = x.get("weight", 1.0)
    if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not math.isfinite(weight):
        raise StudyError(f"{study.path}: key '{key}.weight' expects a number, but got {weight!r}")
    return Term(metric, profile, float(weight), bool(x.get("abs", False)))


def _constraint(study: Study, i: int, x: dict) -> Constraint:
    key = f"tune.constraints[{i}]"
    metric, profile = _metric_and_profile(study, key, x, {"metric", "profile", "min", "max", "abs"})
    bounds = {}
    for b in ("min", "max"):
        v = x.get(b)
        if v is not None and v != "baseline" and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise StudyError(f"{study.path}: key '{key}.{b}' expects a number or \"baseline\", but got {v!r}")
        bounds[b] = float(v) if isinstance(v, (int, float)) else v
    if bounds["min"] is None and bounds["max"] is None:
        raise StudyError(f"{study.path}: key '{key}' needs 'min' or 'max'")
    return Constraint(metric, profile, bounds["min"], bounds["max"], bool(x.get("abs", False)))


def _baseline(study: Study, i: int, x: dict) -> Baseline:
    key = f"tune.baseline[{i}]"
    bad = sorted(set(x) - {"name", "controller", "set"})
    if bad:
        raise StudyError(f"{study.path}: unknown key '{key}.{bad[0]}'; valid keys: name, controller, set")
    ctrl = x.get("controller")
    if ctrl not in CONTROLLERS:
        raise StudyError(f"{study.path}: key '{key}.controller' expects one of {', '.join(CONTROLLERS)}, but got {ctrl!r}")
    values = x.get("set", {})
    for prof in study.profiles:
        try:
            check_point(study, prof, values, f"baseline {i}")
        except StudyError as err:
            raise StudyError(f"key '{key}.set': {err}") from err
    return Baseline(str(x.get("name", f"{ctrl}{i}")), ctrl, values)
