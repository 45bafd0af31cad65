"""Parameter files: a TOML ``[set]`` table of ``NAME = VALUE``, as ``bench identify`` writes them.

``bench sim``, ``bench run`` and ``bench validate`` take one with ``--params FILE``; ``--set`` given beside it
wins. Names and values are checked where they are applied (SimParams.with_overrides), as ``--set``'s are.
"""

from __future__ import annotations

from pathlib import Path

from profiles.model import read_toml

from .errors import BenchError


def read(path: str | Path) -> dict[str, object]:
    path = Path(path)
    data = read_toml(path, BenchError)  # the profiles' bounded reader: size, UTF-8, nesting, each one line
    table = data.get("set")
    if not isinstance(table, dict):
        raise BenchError(f"parameter file '{path}' has no [set] table; expected [set] with NAME = VALUE lines")
    out: dict[str, object] = {}
    for name, value in table.items():
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            raise BenchError(f"parameter file '{path}': expected a number or an option name for '{name}', but got {value!r}")
        out[name] = value
    return out


def overrides(params_file: str | None, assignments: dict[str, str]) -> dict[str, object]:
    """A parameter file's values, then ``--set``'s on top."""
    return {**(read(params_file) if params_file else {}), **assignments}
