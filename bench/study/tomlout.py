"""Writing the small TOML files studies produce (a tuned parameter set; profiles have profiles.model.to_toml).

Python reads TOML but does not write it; these files hold only strings, numbers, booleans and tables,
and floats are written with ``repr`` so that reading them back gives the same bits.
"""

from __future__ import annotations

import json
import math


def value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a JSON string is a valid TOML basic string
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{key(k)} = {value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(value(x) for x in v) + "]"
    raise TypeError(f"expected a TOML value, but got {type(v).__name__}")


def key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() and k.isascii() else json.dumps(k)


def dumps(data: dict, header: str = "") -> str:
    """Top-level scalars first, then one ``[table]`` per dict value (deeper dicts inline)."""
    lines = [f"# {h}" for h in header.splitlines()] if header else []
    for k, v in data.items():
        if not isinstance(v, dict):
            lines.append(f"{key(k)} = {value(v)}")
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"\n[{key(k)}]")
            lines.extend(f"{key(kk)} = {value(vv)}" for kk, vv in v.items())
    return "\n".join(lines) + "\n"
