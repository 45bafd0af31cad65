"""What a study varies: one parameter's values, range or distribution, and how a unit draw maps onto it.

Every sampler draws points in the unit cube (a grid's points are listed instead); each parameter turns
its coordinate u in [0, 1) into a value through its inverse distribution function, around a nominal
value (the parameter's default, the study's ``[set]`` value, or the profile's own field).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import StudyError

DISTRIBUTIONS = ("uniform", "relative", "normal")
_KEYS = {
    "values": ("values",),
    "uniform": ("distribution", "min", "max", "log", "steps"),
    "relative": ("distribution", "pct", "steps"),
    "normal": ("distribution", "mean", "std", "std_pct", "min", "max"),
}


@dataclass(frozen=True)
class ParamSpec:
    """One varied parameter; ``key`` is where it came from in the study file, for error messages."""

    name: str
    key: str
    kind: str  # "values" or one of DISTRIBUTIONS
    values: tuple = ()
    low: float | None = None
    high: float | None = None
    log: bool = False
    steps: int | None = None
    pct: float | None = None
    mean: float | None = None
    std: float | None = None
    std_pct: float | None = None

    @property
    def is_text(self) -> bool:
        return self.kind == "values" and any(isinstance(v, str) for v in self.values)

    def bounds(self, nominal: float | None) -> tuple[float, float]:
        """The range [low, high] of a uniform or relative parameter at ``nominal``."""
        if self.kind == "relative":
            nominal = self._need_nominal(nominal)
            a, b = nominal * (1 - self.pct / 100), nominal * (1 + self.pct / 100)
            return (min(a, b), max(a, b))
        return (self.low, self.high)

    def grid(self, nominal: float | None) -> list:
        """The values a grid takes: the listed ones, or ``steps`` values spaced evenly over the range."""
        if self.kind == "values":
            return list(self.values)
        if self.steps is None:
            raise StudyError(f"key '{self.key}': a grid needs 'steps' with a range (or 'values')")
        low, high = self.bounds(nominal)
        if self.steps == 1:
            return [0.5 * (low + high)]
        if self.log:
            return list(np.geomspace(low, high, self.steps))
        return list(np.linspace(low, high, self.steps))

    def from_unit(self, u: np.ndarray, nominal: float | None) -> list:
        """Values for unit draws ``u`` (each in [0, 1)): the inverse distribution function."""
        if self.kind == "values":
            idx = np.minimum((u * len(self.values)).astype(int), len(self.values) - 1)
            return [self.values[i] for i in idx]
        if self.kind == "normal":
            from scipy.stats import norm

            mean = self._need_nominal(nominal) if self.mean is None else self.mean
            std = self.std if self.std is not None else abs(mean) * self.std_pct / 100
            lo = 0.0 if self.low is None else norm.cdf((self.low - mean) / std)
            hi = 1.0 if self.high is None else norm.cdf((self.high - mean) / std)
            return list(mean + std * norm.ppf(lo + u * (hi - lo)))  # truncated at min/max when given
        low, high = self.bounds(nominal)
        if self.log:
            return list(np.exp(np.log(low) + u * (np.log(high) - np.log(low))))
        return list(low + u * (high - low))

    def extremes(self, nominal: float | None) -> list:
        """Values that bound what the parameter can take, to check against the model before any point runs."""
        if self.kind == "values":
            return list(self.values)
        if self.kind == "normal":
            return [v for v in (self.low, self.high) if v is not None]
        return list(self.bounds(nominal))

    def _need_nominal(self, nominal: float | None) -> float:
        if nominal is None or isinstance(nominal, str):
            raise StudyError(f"key '{self.key}': a relative or normal distribution needs a numeric nominal value;"
                             f" '{self.name}' has {nominal!r}: give 'values', or 'min' and 'max'")
        return float(nominal)


def parse_spec(name: str, key: str, table: object) -> ParamSpec:
    """A ``[parameters]`` entry, checked for shape and for ranges that cannot be drawn from."""
    if not isinstance(table, dict):
        raise StudyError(f"key '{key}' expects a table like {{ min = 1.0, max = 2.0 }}, but got {table!r}")
    if "values" in table:
        kind = "values"
    else:
        kind = table.get("distribution", "relative" if "pct" in table else "uniform")
        if kind not in DISTRIBUTIONS:
            raise StudyError(f"key '{key}.distribution' expects one of {', '.join(DISTRIBUTIONS)}, but got {kind!r}")
    unknown = sorted(set(table) - set(_KEYS[kind]))
    if unknown:
        raise StudyError(f"unknown key '{key}.{unknown[0]}' for a {kind} parameter; valid keys: {', '.join(_KEYS[kind])}")
    get = _Getter(table, key)
    if kind == "values":
        values = table["values"]
        if not isinstance(values, list) or not values:
            raise StudyError(f"key '{key}.values' expects a non-empty list, but got {values!r}")
        for v in values:
            if isinstance(v, bool) or not isinstance(v, (int, float, str)):
                raise StudyError(f"key '{key}.values' expects numbers or option names, but got {v!r}")
        return ParamSpec(name, key, kind, values=tuple(float(v) if not isinstance(v, str) else v for v in values))
    steps = get.number("steps", None)
    if steps is not None and (steps < 1 or steps != int(steps)):
        raise StudyError(f"key '{key}.steps' expects a whole number >= 1, but got {steps!r}")
    steps = None if steps is None else int(steps)
    if kind == "uniform":
        low, high = get.number("min"), get.number("max")
        log = table.get("log", False)
        if not isinstance(log, bool):
            raise StudyError(f"key '{key}.log' expects true or false, but got {log!r}")
        if not low <= high:
            raise StudyError(f"key '{key}': expected min <= max, but got min {low:g} and max {high:g}")
        if log and low <= 0:
            raise StudyError(f"key '{key}': a log range needs min > 0, but got {low:g}")
        return ParamSpec(name, key, kind, low=low, high=high, log=log, steps=steps)
    if kind == "relative":
        pct = get.number("pct")
        if not 0 < pct < 100:
            raise StudyError(f"key '{key}.pct' expects a percentage in (0, 100), but got {pct:g}")
        return ParamSpec(name, key, kind, pct=pct, steps=steps)
    std, std_pct = get.number("std", None), get.number("std_pct", None)
    if (std is None) == (std_pct is None):
        raise StudyError(f"key '{key}': a normal distribution needs one of 'std' or 'std_pct'")
    if (std if std is not None else std_pct) <= 0:
        raise StudyError(f"key '{key}': the standard deviation must be > 0, but got {std if std is not None else std_pct:g}")
    low, high = get.number("min", None), get.number("max", None)
    if low is not None and high is not None and not low < high:
        raise StudyError(f"key '{key}': expected min < max, but got min {low:g} and max {high:g}")
    return ParamSpec(name, key, kind, low=low, high=high, mean=get.number("mean", None), std=std, std_pct=std_pct)


class _Getter:
    def __init__(self, table: dict, key: str):
        self.table, self.key = table, key

    def number(self, name: str, default=...) -> float | None:
        if name not in self.table:
            if default is ...:
                raise StudyError(f"missing required key '{self.key}.{name}'")
            return default
        v = self.table[name]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise StudyError(f"key '{self.key}.{name}' expects a finite number, but got {v!r}")
        return float(v)
