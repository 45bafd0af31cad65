"""Declared ranges of parameters (the DSP's and the simulated hardware's): what a value may be before anything runs."""

from __future__ import annotations

import math
from dataclasses import dataclass

from .catalogue import f32


@dataclass(frozen=True)
class Range:
    """The values a numeric parameter may take: a closed interval, optionally of whole numbers only.

    Bounded on purpose: a value outside is refused before anything runs, so that no parameter can
    overflow the wire's float32, put a NaN into the plant, or make one compiled call last for hours.
    """

    lo: float
    hi: float
    integer: bool = False

    def __post_init__(self):
        # the ends as the DSP's float32 holds them count as inside: a value at an end survives the rounding.
        # Computed once: every point of a study checks every parameter three times (docs/PERFORMANCE.md)
        object.__setattr__(self, "_inside", (min(self.lo, f32(self.lo)), max(self.hi, f32(self.hi))))

    def contains(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        lo, hi = self._inside
        if not lo <= value <= hi:
            return False
        return not self.integer or value == math.floor(value)

    def describe(self, unit: str = "") -> str:
        """``in [0, 1e+06] 1/s`` or ``a whole number in [1, 100]``."""
        text = f"in [{self.lo:g}, {self.hi:g}]"
        if unit and unit != "-":
            text += f" {unit}"
        return ("a whole number " if self.integer else "") + text


def closed(lo: float, hi: float, *, integer: bool = False) -> Range:
    # closed intervals only: an open end at 0 or 1 would round onto the end itself in the DSP's float32
    return Range(float(lo), float(hi), integer)
