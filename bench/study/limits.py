"""How far a metric is past its limit: the one measure the worst-point ranking and the tuner's constraints share."""

from __future__ import annotations

from profiles.model import Limit


def excess(value: float, limit: Limit) -> float:
    """Distance past the nearer bound in units of the limit's size: > 0 failed, <= 0 within."""
    v = abs(value) if limit.abs else value
    bounds = [b for b in (limit.min, limit.max) if b is not None]
    scale = max(max(abs(b) for b in bounds), 1e-12)
    over = [(v - limit.max) / scale] if limit.max is not None else []
    under = [(limit.min - v) / scale] if limit.min is not None else []
    return max(over + under)


def from_table(spec: dict) -> Limit:
    """A limit as a profile's TOML (and a table's metadata) spells it."""
    return Limit(spec.get("min"), spec.get("max"), spec.get("abs", False))
