"""A study's points: the samplers (grid, random / Monte Carlo, Latin hypercube) times profiles x controllers.

A sample is drawn once and shared by every profile and controller, so controllers are compared on the
same draws. Every point is checked against the model here, before any point runs.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from profiles.errors import ProfileError
from sim_backend.errors import ParameterError

from .errors import StudyError
from .model import Study, is_profile_field, with_fields


@dataclass(frozen=True)
class Point:
    """One ``bench sim`` run of the study: a profile, a controller and the varied values."""

    point_id: str
    sample: int
    profile: str
    controller: str
    values: dict  # varied name -> value (SimParams names and profile fields)

    @property
    def sim_values(self) -> dict:
        return {k: v for k, v in self.values.items() if not is_profile_field(k)}

    @property
    def field_values(self) -> dict:
        return {k: v for k, v in self.values.items() if is_profile_field(k)}


def unit_draws(study: Study, n: int, seed_offset: int = 0) -> np.ndarray:
    """``n`` points in the unit cube, one column per parameter, reproducible from the study's seed."""
    d = len(study.parameters)
    if study.method == "lhs" and d:
        from scipy.stats import qmc

        return qmc.LatinHypercube(d=d, rng=np.random.default_rng(study.seed + seed_offset)).random(n)
    return np.random.default_rng(study.seed + seed_offset).random((n, d))


def samples(study: Study) -> list[dict]:
    """Per sample, per profile, the varied values: ``[{profile: {name: value}}]``."""
    out: list[dict] = []
    if study.method == "grid":
        per_profile = {}
        for name, prof in study.profiles.items():
            axes = [spec.grid(study.nominal(spec.name, prof)) for spec in study.parameters]
            per_profile[name] = list(itertools.product(*axes))
        n = len(next(iter(per_profile.values())))
        for i in range(n):
            out.append({name: {spec.name: _plain(combo[i][k]) for k, spec in enumerate(study.parameters)}
                        for name, combo in per_profile.items()})
        return out
    u = unit_draws(study, study.n_points)
    columns = {name: [spec.from_unit(u[:, k], study.nominal(spec.name, prof)) for k, spec in enumerate(study.parameters)]
               for name, prof in study.profiles.items()}
    for i in range(study.n_points):
        out.append({name: {spec.name: _plain(cols[k][i]) for k, spec in enumerate(study.parameters)}
                    for name, cols in columns.items()})
    return out


def _plain(value):
    return value if isinstance(value, str) else float(value)


def points(study: Study) -> list[Point]:
    """Every point of the study, checked: a value the model refuses stops the study before it starts."""
    out = []
    for i, per_profile in enumerate(samples(study)):
        for prof_name, values in per_profile.items():
            check_point(study, prof_name, values, f"sample {i}")
            for ctrl in study.controllers[prof_name]:
                out.append(Point(f"{i:06d}/{prof_name}/{ctrl}", i, prof_name, ctrl, values))
    return out


def check_point(study: Study, prof_name: str, values: dict, what: str) -> None:
    sim = {k: v for k, v in values.items() if not is_profile_field(k)}
    try:
        study.base_params().with_overrides(sim)
        with_fields(study.profiles[prof_name], {k: v for k, v in values.items() if is_profile_field(k)})
    except (ParameterError, ProfileError) as err:
        culprit = next((s.key for s in study.parameters if f"'{s.name.rpartition('.')[2]}'" in str(err)), "parameters")
        shown = ", ".join(f"{k}={v:.6g}" if not isinstance(v, str) else f"{k}={v}" for k, v in values.items())
        raise StudyError(f"{study.path}: key '{culprit}': {what} ({shown}) is refused: {err}; narrow the range or "
                         f"truncate it with min/max") from err
