"""The study file: profiles x controllers x what varies, loaded and checked before any point runs.

A study names built-in or file profiles, the controllers, fixed ``[set]`` values, an optional load
schedule that replaces every profile's, and ``[parameters]``: any ``bench sim --set`` name or a
profile field (``duration_s``, ``reference.amplitude_rad``, ``load.stiffness_nm_per_rad``, ...).
Everything is checked up front, every planned point included, with errors naming the key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

from profiles import model as profile_model
from profiles.errors import ProfileError
from profiles.model import CONTROLLERS, Profile
from sim_backend.errors import ParameterError
from sim_backend.params import SimParams

from ..simrun import DEFAULT_SAMPLE_RATE_HZ, log_every_for
from .errors import StudyError
from .spec import ParamSpec, parse_spec

METHODS = ("grid", "random", "lhs", "montecarlo")  # montecarlo: independent draws, as random
_TOP_KEYS = ("name", "description", "seed", "profiles", "controllers", "duration_s", "sample_rate_hz", "set",
             "load", "sampling", "parameters", "tune")
_SIM_NAMES = frozenset(f.name for f in dataclasses.fields(SimParams))


def is_profile_field(name: str) -> bool:
    return name == "duration_s" or name.startswith(("reference.", "load."))


@dataclass(frozen=True)
class Study:
    path: Path
    name: str
    description: str
    seed: int
    profiles: dict[str, Profile]  # by name, with the study's duration, load and fixed fields applied
    controllers: dict[str, tuple[str, ...]]  # profile name -> controllers to run it with
    fixed: dict[str, object]  # [set] values of SimParams names
    sample_rate_hz: float
    method: str
    n_points: int | None
    parameters: tuple[ParamSpec, ...]
    source_text: str
    digest: str
    tune: dict = field(default_factory=dict)

    @property
    def sim_parameters(self) -> tuple[ParamSpec, ...]:
        return tuple(p for p in self.parameters if not is_profile_field(p.name))

    def base_params(self) -> SimParams:
        return SimParams().with_overrides(self.fixed)

    def nominal(self, name: str, profile: Profile):
        if is_profile_field(name):
            return profile_field(profile, name)
        return getattr(self.base_params(), name)


def profile_to_dict(p: Profile) -> dict:
    """A profile as its TOML table (the inverse of profiles.model.from_dict)."""
    limits = {}
    for metric, lim in p.limits.items():
        spec = {k: v for k, v in (("min", lim.min), ("max", lim.max)) if v is not None}
        limits[metric] = spec | ({"abs": True} if lim.abs else {})
    return {"name": p.name, "description": p.description, "duration_s": p.duration_s, "controller": p.controller,
            "reference": {"kind": p.reference.kind, **p.reference.params},
            "load": {"kind": p.load.kind, **p.load.params}, "limits": limits}


def profile_field(p: Profile, name: str) -> float:
    if name == "duration_s":
        return p.duration_s
    section, _, key = name.partition(".")
    return (p.reference if section == "reference" else p.load).params[key]


def with_fields(p: Profile, values: dict[str, object], where: str = "<study>") -> Profile:
    """The profile with fields replaced, validated as a profile file would be."""
    if not values:
        return p
    data = profile_to_dict(p)
    for name, value in values.items():
        if name == "duration_s":
            data[name] = value
        else:
            section, _, key = name.partition(".")
            data[section][key] = value
    return dataclasses.replace(profile_model.from_dict(data, where), source=p.source)


def load(path: str | Path) -> Study:
    path = Path(path)
    text = profile_model.read_text(path, StudyError)  # the profiles' bounded UTF-8 reader
    data = profile_model.parse_toml(text.encode(), str(path), StudyError)
    try:
        return _build(path, text, data)
    except StudyError as err:
        raise StudyError(f"{path}: {err}") from err


def _build(path: Path, text: str, data: dict) -> Study:
    unknown = sorted(set(data) - set(_TOP_KEYS))
    if unknown:
        raise StudyError(f"unknown key '{unknown[0]}'; valid keys: {', '.join(_TOP_KEYS)}")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise StudyError(f"key 'seed' expects a whole number >= 0, but got {seed!r}")
    fixed_all = _table(data, "set")
    fixed = {k: v for k, v in fixed_all.items() if not is_profile_field(k)}
    _check_sim_values(fixed, "set")
    profiles = _profiles(path, data, {k: v for k, v in fixed_all.items() if is_profile_field(k)})
    controllers = _controllers(data, profiles)
    rate = _number(data, "sample_rate_hz", DEFAULT_SAMPLE_RATE_HZ)
    try:
        log_every_for(SimParams().with_overrides(fixed), rate)
    except ParameterError as err:
        raise StudyError(f"key 'sample_rate_hz': {err}") from err
    sampling = _table(data, "sampling")
    bad = sorted(set(sampling) - {"method", "points"})
    if bad:
        raise StudyError(f"unknown key 'sampling.{bad[0]}'; valid keys: method, points")
    method = sampling.get("method", "grid")
    if method not in METHODS:
        raise StudyError(f"key 'sampling.method' expects one of {', '.join(METHODS)}, but got {method!r}")
    n_points = sampling.get("points")
    if method != "grid" and "tune" not in data:
        if isinstance(n_points, bool) or not isinstance(n_points, int) or n_points < 1:
            raise StudyError(f"key 'sampling.points' expects a whole number >= 1 for method {method}, but got {n_points!r}")
    elif method == "grid" and n_points is not None:
        raise StudyError("key 'sampling.points' does not apply to a grid (its size is the product of the steps)")
    specs = tuple(parse_spec(name, f"parameters.{name}", t) for name, t in _table(data, "parameters").items())
    for spec in specs:
        _check_name(spec.name, spec.key, profiles)
    tune = _table(data, "tune")
    digest = hashlib.sha256(json.dumps({"study": data, "profiles": {n: profile_to_dict(p) for n, p in profiles.items()}},
                                       sort_keys=True, default=str).encode()).hexdigest()[:16]
    study = Study(path, data.get("name", path.stem), data.get("description", ""), seed, profiles, controllers, fixed,
                  rate, method, n_points, specs, text, digest, tune)
    for spec in specs:
        _check_extremes(study, spec)
    return study


def _table(data: dict, key: str) -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise StudyError(f"key '{key}' expects a table, but got {value!r}")
    return value


def _number(data: dict, key: str, default: float) -> float:
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise StudyError(f"key '{key}' expects a number > 0, but got {value!r}")
    return float(value)


def _check_sim_values(values: dict, section: str) -> None:
    for name, value in values.items():
        if name not in _SIM_NAMES:
            raise StudyError(f"unknown parameter '{section}.{name}'; valid names: any of `bench sim --set` "
                             f"({', '.join(sorted(_SIM_NAMES))}) or duration_s, reference.*, load.*")
        try:
            SimParams().with_overrides({name: value})
        except ParameterError as err:
            raise StudyError(f"key '{section}.{name}': {err}") from err


def _profiles(path: Path, data: dict, fixed_fields: dict) -> dict[str, Profile]:
    names = data.get("profiles")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise StudyError(f"key 'profiles' expects a non-empty list of built-in names or TOML paths, but got {names!r}")
    duration = data.get("duration_s")
    load_table = data.get("load")
    out: dict[str, Profile] = {}
    for entry in names:
        local = path.parent / entry
        try:
            prof = profile_model.load(str(local) if "/" in entry or entry.endswith(".toml") else entry)
            d = profile_to_dict(prof)
            if duration is not None:
                d["duration_s"] = duration
            if load_table is not None:
                d["load"] = load_table
            prof = with_fields(profile_model.from_dict(d, prof.source), fixed_fields)
        except ProfileError as err:
            raise StudyError(f"key 'profiles' ({entry}): {err}") from err
        if prof.name in out:
            raise StudyError(f"key 'profiles': two profiles are named '{prof.name}'; give them distinct names")
        out[prof.name] = prof
    return out


def _controllers(data: dict, profiles: dict[str, Profile]) -> dict[str, tuple[str, ...]]:
    given = data.get("controllers")
    if given is None:
        return {name: (p.controller,) for name, p in profiles.items()}
    if not isinstance(given, list) or not given or any(c not in CONTROLLERS for c in given):
        raise StudyError(f"key 'controllers' expects a list of {', '.join(CONTROLLERS)}, but got {given!r}")
    return {name: tuple(dict.fromkeys(given)) for name in profiles}


def _check_name(name: str, key: str, profiles: dict[str, Profile]) -> None:
    if not is_profile_field(name):
        if name not in _SIM_NAMES:
            raise StudyError(f"unknown parameter '{key}'; valid names: any of `bench sim --set` "
                             f"({', '.join(sorted(_SIM_NAMES))}) or duration_s, reference.*, load.*")
        return
    for prof in profiles.values():
        try:
            profile_field(prof, name)
        except KeyError:
            section, _, _ = name.partition(".")
            wave = prof.reference if section == "reference" else prof.load
            raise StudyError(f"unknown parameter '{key}': profile '{prof.name}' has a {section} of kind "
                             f"'{wave.kind}' with fields {', '.join(sorted(wave.params)) or 'none'}") from None


def _check_extremes(study: Study, spec: ParamSpec) -> None:
    """Each bound of a parameter's range must be a value the model accepts (with the fixed values)."""
    for prof in study.profiles.values():
        for value in spec.extremes(study.nominal(spec.name, prof)):
            try:
                if is_profile_field(spec.name):
                    with_fields(prof, {spec.name: value})
                else:
                    study.base_params().with_overrides({spec.name: value})
            except (ParameterError, ProfileError) as err:
                raise StudyError(f"key '{spec.key}': the range reaches {value!r}, which is refused: {err}") from err
