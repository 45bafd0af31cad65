"""Test plans: an ordered list of steps for one unit, each a profile with its overrides, read and checked.

A plan file (TOML) names its steps; each step runs a profile (built-in or a file, relative to the plan)
with optional overrides: the controller, ``set`` values, a duration, limits that replace the profile's
for a metric, and what to do when the step fails (``stop`` or ``continue``). ``[unit]`` gives identity
fields (part number, batch) that the command line may complete (the serial number). ``[drift]`` states,
per metric, how far a unit may move from its own first acceptance before the history flags it.
Everything is checked when the plan is loaded, before anything moves. Built-in plans: ``bench/plans/``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from profiles import model
from profiles.errors import ProfileError
from profiles.model import Limit, Profile, _Reader, check_name, parse_limits, read_toml
from sim_backend.params import SimParams

from .errors import BenchError

BUILTIN_DIR = Path(__file__).resolve().parent / "plans"
ON_FAIL = ("stop", "continue")
UNIT_FIELDS = ("serial", "part_number", "batch")
MAX_STEPS = 100
# Drift tolerances a plan gets unless it states its own: relative change from the unit's first acceptance.
DEFAULT_DRIFT = {"backlash_width_motor_rad": 0.2, "bandwidth_hz": 0.1, "limit_cycle_rad": 0.5}


@dataclass(frozen=True)
class Step:
    name: str
    profile: Profile
    controller: str
    overrides: dict[str, object] = field(default_factory=dict)
    on_fail: str = "stop"


@dataclass(frozen=True)
class Plan:
    name: str
    description: str
    steps: tuple[Step, ...]
    unit: dict[str, str]
    drift: dict[str, float]
    source: str = ""

    def with_unit(self, **fields: str | None) -> "Plan":
        unit = dict(self.unit)
        unit.update({k: v for k, v in fields.items() if v})
        return dataclasses.replace(self, unit=unit)


def builtin_names() -> list[str]:
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def resolve(name_or_path: str) -> Path:
    builtin = BUILTIN_DIR / f"{name_or_path}.toml"
    if "/" not in name_or_path and not name_or_path.endswith(".toml") and builtin.is_file():
        return builtin
    path = Path(name_or_path)
    if path.is_file():
        return path
    raise BenchError(f"no plan '{name_or_path}': expected a built-in name ({', '.join(builtin_names())}) or a TOML file path")


def load(name_or_path: str) -> Plan:
    path = resolve(name_or_path)
    try:
        return from_dict(read_toml(path), path)
    except ProfileError as err:  # the shared reader's errors: the plan's own, reported as such
        raise BenchError(str(err)) from err


def from_dict(data: dict, path: Path) -> Plan:
    where = str(path)
    r = _Reader(data, where)
    name = r.get("name", str)
    check_name(name, f"{where}: key 'name'")
    description = r.get("description", str, "")
    unit_table = _Reader(r.get("unit", dict, {}), where, "unit.")
    unit = {k: v for k in UNIT_FIELDS if (v := unit_table.get(k, str, ""))}
    for key, value in unit.items():
        check_name(value, f"{where}: key 'unit.{key}'")
    unit_table.finish()
    drift = dict(DEFAULT_DRIFT)
    drift_table = r.get("drift", dict, {})
    for metric in drift_table:
        drift[metric] = _Reader(drift_table, where, "drift.").in_range(
            metric, _Reader(drift_table, where, "drift.").get(metric, float), 0.0, 100.0, "(relative)")
    steps_data = r.get("step", list)
    r.finish()
    if not 1 <= len(steps_data) <= MAX_STEPS:
        raise BenchError(f"{where}: key 'step' must hold 1 to {MAX_STEPS} steps ([[step]] tables), but got {len(steps_data)}")
    steps, names = [], set()
    for i, table in enumerate(steps_data):
        if not isinstance(table, dict):
            raise BenchError(f"{where}: step {i + 1} must be a [[step]] table, but got {table!r}")
        step = _step(table, where, f"step[{i + 1}].", path.parent)
        if step.name in names:
            raise BenchError(f"{where}: two steps are named '{step.name}'; step names must be unique")
        names.add(step.name)
        steps.append(step)
    return Plan(name, description, tuple(steps), unit, drift, where)


def _step(table: dict, where: str, prefix: str, folder: Path) -> Step:
    r = _Reader(table, where, prefix)
    profile_name = r.get("profile", str)
    relative = folder / profile_name
    try:
        profile = model.load(str(relative) if relative.is_file() else profile_name)
    except ProfileError as err:
        raise BenchError(f"{where}: key '{prefix}profile': {err}") from err
    name = r.get("name", str, profile.name)
    check_name(name, f"{where}: key '{prefix}name'")
    controller = r.get("controller", str, profile.controller)
    if controller not in model.CONTROLLERS:
        raise BenchError(f"{where}: key '{prefix}controller' expects one of {', '.join(model.CONTROLLERS)},"
                         f" but got '{controller}'")
    overrides = dict(r.get("set", dict, {}))
    try:
        SimParams().with_overrides(overrides)  # an unknown name or a value out of range is refused now
    except Exception as err:
        raise BenchError(f"{where}: key '{prefix}set': {err}") from err
    duration = r.get("duration_s", float, None)
    if duration is not None:
        profile = profile.with_duration(r.in_range("duration_s", duration, *model.DURATION_RANGE_S, "s"))
    limits: dict[str, Limit] = parse_limits(r.get("limits", dict, {}), where, f"{prefix}limits")
    if limits:
        profile = dataclasses.replace(profile, limits={**profile.limits, **limits})
    on_fail = r.get("on_fail", str, "stop")
    if on_fail not in ON_FAIL:
        raise BenchError(f"{where}: key '{prefix}on_fail' expects one of {', '.join(ON_FAIL)}, but got '{on_fail}'")
    r.finish()
    return Step(name, profile, controller, overrides, on_fail)
