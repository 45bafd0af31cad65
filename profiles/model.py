"""The profile model: a TOML file's reference, duration, controller, load schedule and pass/fail limits.

Loading validates everything up front: an unknown key, a wrong type or a missing field is an error
naming the key and the file. Built-in profiles live in ``profiles/builtin/NAME.toml``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import ProfileError

if TYPE_CHECKING:  # numpy only in annotations: bench run's options, and its devices' early start, need no numpy
    import numpy as np

BUILTIN_DIR = Path(__file__).resolve().parent / "builtin"
MAX_FILE_BYTES = 1 << 20  # a profile is a few hundred bytes; anything this large is not one
MAX_NAME_CHARS = 64
MAX_DESCRIPTION_CHARS = 500
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9 ._+-]*")
NAME_CHARACTERS = "letters, digits, space and . _ + - (starting with a letter or digit)"

# Declared ranges, checked at load (min, max, unit). Bounded so that a profile can neither overflow
# the float32 the devices hold it in nor make the envelope check or a run unbounded in cost; the
# bench's own limits (travel, current, torque) are the envelope check's business, not these.
DURATION_RANGE_S = (0.01, 86_400.0)  # at least 10 telemetry samples; at most one day
PARAM_RANGES: dict[str, tuple[float, float, str]] = {
    "amplitude_rad": (-10.0, 10.0, "rad"),
    "offset_rad": (-10.0, 10.0, "rad"),
    "phase_rad": (-2 * math.pi, 2 * math.pi, "rad"),
    "start_s": (0.0, DURATION_RANGE_S[1], "s"),
    "frequency_hz": (1e-3, 1000.0, "Hz"),  # up to the telemetry rate: a faster reference cannot be judged
    "dwell_s": (1e-3, DURATION_RANGE_S[1], "s"),
    "f0_hz": (1e-3, 1000.0, "Hz"),
    "f1_hz": (1e-3, 1000.0, "Hz"),
    "sweep_s": (1e-3, DURATION_RANGE_S[1], "s"),
    "torque_nm": (-1e4, 1e4, "N·m"),
    "stiffness_nm_per_rad": (-1e6, 1e6, "N·m/rad"),
    "amplitude_nm": (-1e4, 1e4, "N·m"),
    "offset_nm": (-1e4, 1e4, "N·m"),
    "damping_nms_per_rad": (0.0, 1e5, "N·m·s/rad"),
}
LIMIT_MAGNITUDE = 1e30  # a pass/fail bound beyond this is a typo, not a requirement
# the position controllers the DSP (and sim_backend) implement; order is the code, on the wire the DBC's
# Controllers value table (tests/test_codec.py holds the two equal)
CONTROLLERS = ("cnftsmc", "pid", "binv")

# Metric names a profile may put limits on (bench/metrics.py computes them).
METRIC_NAMES = (
    "rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_rad", "limit_cycle_rad",
    "rms_error_rad", "max_error_rad", "gain", "phase_lag_deg", "peak_iq_a", "peak_voltage_v",
    "voltage_saturated_frac", "current_saturated_frac", "chattering_a_per_s", "hf_current_rms_a",
    "gap_crossings_per_s",
)


# The [scope] table's keys and types: the DSP's capture buffer for the run (bench/scope.py checks the
# channel names and sizes against the protocol's, which this layer does not import).
SCOPE_KEYS: dict[str, type] = {"channels": list, "length_samples": int, "pretrigger_samples": int, "decimation": int,
                               "trigger": str, "trigger_channel": str, "trigger_level": float, "trigger_time_s": float}


@dataclass(frozen=True)
class Limit:
    """Pass/fail bounds on one metric; either may be None. ``abs`` judges |value|."""

    min: float | None = None
    max: float | None = None
    abs: bool = False

    def check(self, value: float | None) -> bool | None:
        """True/False, or None when the metric does not apply (value is None)."""
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return None
        v = abs(value) if self.abs else value
        if self.min is not None and v < self.min:
            return False
        if self.max is not None and v > self.max:
            return False
        return True

    def describe(self) -> str:
        name = "|x|" if self.abs else "x"
        parts = []
        if self.min is not None:
            parts.append(f"{name} >= {self.min:g}")
        if self.max is not None:
            parts.append(f"{name} <= {self.max:g}")
        return ", ".join(parts)


@dataclass(frozen=True)
class Waveform:
    kind: str
    params: dict[str, float]


@dataclass(frozen=True)
class Profile:
    name: str
    description: str
    duration_s: float
    controller: str
    reference: Waveform
    load: Waveform
    limits: dict[str, Limit] = field(default_factory=dict)
    source: str = ""
    scope: dict[str, Any] | None = None  # the [scope] table, keys and types checked (parse_scope)

    def reference_code(self) -> tuple[int, np.ndarray]:
        # with numpy: imported when a profile is used, not with the model (the CLI's options)
        from . import kinds

        kind = self.reference.kind
        return kinds.REFERENCE_KINDS.index(kind), kinds.pack(kinds.REFERENCE_PARAMS[kind], self.reference.params)

    def load_code(self) -> tuple[int, np.ndarray]:
        from . import kinds

        kind = self.load.kind
        return kinds.LOAD_KINDS.index(kind), kinds.pack(kinds.LOAD_PARAMS[kind], self.load.params)

    def with_scope(self, table: dict[str, Any] | None, where: str = "--scope") -> "Profile":
        return dataclasses.replace(self, scope=None if table is None else parse_scope(table, where))

    def with_duration(self, duration_s: float) -> "Profile":
        check_duration(duration_s, "the duration")
        return dataclasses.replace(self, duration_s=duration_s)


def check_duration(duration_s: float, what: str) -> None:
    lo, hi = DURATION_RANGE_S
    if not (isinstance(duration_s, (int, float)) and lo <= duration_s <= hi):
        raise ProfileError(f"{what} must be in [{lo:g}, {hi:g}] s, but got {duration_s!r}")


def check_name(name: str, what: str) -> None:
    """A profile name: short, printable, and safe to put in a file name (a log is named after it)."""
    if not 1 <= len(name) <= MAX_NAME_CHARS:
        raise ProfileError(f"{what} must have 1 to {MAX_NAME_CHARS} characters, but got {len(name)}")
    if not NAME_PATTERN.fullmatch(name):
        bad = next((c for c in name if not NAME_PATTERN.fullmatch("a" + c)), name[0])
        raise ProfileError(f"{what} may hold only {NAME_CHARACTERS}, but got {name!r} (with {bad!r})")


def file_stem(name: str) -> str:
    """``name`` as a piece of a file name: only ``[A-Za-z0-9._+-]``, never a path, never empty."""
    stem = re.sub(r"[^A-Za-z0-9._+-]", "_", name)[:MAX_NAME_CHARS].lstrip(".")
    return stem or "profile"


# Optional parameters per kind and their defaults; every other listed parameter is required.
_REFERENCE_DEFAULTS = {
    "step": {"start_s": 0.0, "offset_rad": 0.0},
    "sinusoid": {"offset_rad": 0.0, "phase_rad": 0.0},
    "multistep": {"offset_rad": 0.0},
    "triangle": {"offset_rad": 0.0},
    "chirp": {"offset_rad": 0.0},
}
_LOAD_DEFAULTS = {"sinusoid": {"offset_nm": 0.0}}


def builtin_names() -> list[str]:
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def resolve(name_or_path: str) -> Path:
    """A built-in name (``step``) or a path to a TOML file."""
    return resolve_in(BUILTIN_DIR, name_or_path, "profile", ProfileError)


def resolve_in(folder: Path, name_or_path: str, what: str, error: type[Exception]) -> Path:
    """A built-in file of ``folder`` by its name, or a path to a TOML file; ``error`` lists the built-ins."""
    builtin = folder / f"{name_or_path}.toml"
    if "/" not in name_or_path and not name_or_path.endswith(".toml") and builtin.is_file():
        return builtin
    path = Path(name_or_path)
    if path.is_file():
        return path
    names = ", ".join(sorted(p.stem for p in folder.glob("*.toml")))
    raise error(f"no {what} '{name_or_path}': expected a built-in name ({names}) or a TOML file path")


def load(name_or_path: str) -> Profile:
    path = resolve(name_or_path)
    return from_dict(read_toml(path), str(path))


def read_toml(path: Path, error: type[Exception] = ProfileError, max_bytes: int = MAX_FILE_BYTES) -> dict:
    """A small TOML file as a dict; every way it can be unreadable is ``error`` with one line."""
    return _parse(read_text(path, error, max_bytes), str(path), error)


def read_text(path: Path, error: type[Exception] = ProfileError, max_bytes: int = MAX_FILE_BYTES) -> str:
    """A small UTF-8 text file (a profile, a bench.toml), or ``error`` saying why it is not one."""
    try:
        with open(path, "rb") as file:
            data = file.read(max_bytes + 1)
    except OSError as err:
        raise error(f"{path}: cannot read: {err.strerror or err}") from err
    if len(data) > max_bytes:
        raise error(f"{path}: larger than {max_bytes // 1024} KiB; expected a small TOML file")
    return _decode(data, str(path), error)


def parse_toml(data: bytes, where: str, error: type[Exception] = ProfileError) -> dict:
    return _parse(_decode(data, where, error), where, error)


def _decode(data: bytes, where: str, error: type[Exception]) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise error(f"{where}: not UTF-8 text (byte 0x{data[err.start]:02X} at offset {err.start});"
                    " save the file as UTF-8") from err


def _parse(text: str, where: str, error: type[Exception]) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise error(f"{where}: not valid TOML: {err}") from err
    except RecursionError as err:  # tomllib recurses once per nesting level
        raise error(f"{where}: tables or arrays nested too deeply to be a profile or a configuration") from err


class _Reader:
    """Typed access to one TOML table, with errors that name the file and the key."""

    def __init__(self, table: dict, where: str, prefix: str = ""):
        self.table, self.where, self.prefix, self.used = table, where, prefix, set()

    def _key(self, key: str) -> str:
        return f"{self.prefix}{key}"

    def get(self, key: str, kind: type | tuple[type, ...], default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.table:
            if default is ...:
                raise ProfileError(f"{self.where}: missing required key '{self._key(key)}'")
            return default
        value = self.table[key]
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or (kind is float and isinstance(value, bool)):
            names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
            raise ProfileError(
                f"{self.where}: key '{self._key(key)}' expects {_toml_type(names)}, but got {value!r}"
            )
        if kind is float and not math.isfinite(value):
            raise ProfileError(f"{self.where}: key '{self._key(key)}' must be finite, but got {value!r}")
        if kind is str and not value.isprintable():
            raise ProfileError(f"{self.where}: key '{self._key(key)}' holds a control character: {value!r}")
        return value

    def in_range(self, key: str, value: float, lo: float, hi: float, unit: str) -> float:
        if not lo <= value <= hi:
            raise ProfileError(
                f"{self.where}: key '{self._key(key)}' must be in [{lo:g}, {hi:g}] {unit}, but got {value!r}"
            )
        return value

    def finish(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            raise ProfileError(
                f"{self.where}: unknown key '{self._key(unknown[0])}'; valid keys here: {', '.join(sorted(self.used))}"
            )


def _toml_type(name: str) -> str:
    return {"float": "a number", "str": "a string", "dict": "a table", "bool": "true or false"}.get(name, name)


def _waveform(table: dict, where: str, section: str, params: dict, defaults: dict) -> Waveform:
    r = _Reader(table, where, f"{section}.")
    kind = r.get("kind", str)
    if kind not in params:
        raise ProfileError(f"{where}: key '{section}.kind' expects one of {', '.join(params)}, but got '{kind}'")
    r.used.update(params[kind])
    r.finish()  # a misspelt key is reported as unknown before it is reported as missing
    values = {}
    for name in params[kind]:
        values[name] = r.in_range(name, r.get(name, float, defaults.get(kind, {}).get(name, ...)), *PARAM_RANGES[name])
    r.finish()
    return Waveform(kind, values)


def parse_limits(table: dict, where: str, prefix: str = "limits") -> dict[str, Limit]:
    """A ``[limits]`` table: metric = { min = .., max = .., abs = .. }, each checked and named on error."""
    limits = {}
    for metric, spec in table.items():
        if metric not in METRIC_NAMES:
            raise ProfileError(f"{where}: unknown key '{prefix}.{metric}'; valid metrics: {', '.join(METRIC_NAMES)}")
        if not isinstance(spec, dict):
            raise ProfileError(f"{where}: key '{prefix}.{metric}' expects a table like {{ max = 1.0 }}, but got {spec!r}")
        lr = _Reader(spec, where, f"{prefix}.{metric}.")
        bound = (-LIMIT_MAGNITUDE, LIMIT_MAGNITUDE, "")
        lo, hi = (lr.get(k, float, None) for k in ("min", "max"))
        lim = Limit(None if lo is None else lr.in_range("min", lo, *bound),
                    None if hi is None else lr.in_range("max", hi, *bound), lr.get("abs", bool, False))
        lr.finish()
        if lim.min is None and lim.max is None:
            raise ProfileError(f"{where}: key '{prefix}.{metric}' needs 'min' or 'max'")
        limits[metric] = lim
    return limits


def parse_scope(table: dict, where: str) -> dict[str, Any]:
    """A ``[scope]`` table with known keys of the right types (channels: a list of names)."""
    r = _Reader(table, where, "scope.")
    out: dict[str, Any] = {}
    for key, kind in SCOPE_KEYS.items():
        if key in table:
            value = r.get(key, kind)
            if kind is int and isinstance(value, bool):
                raise ProfileError(f"{where}: key 'scope.{key}' expects a whole number, but got {value!r}")
            if kind is list and not all(isinstance(c, str) for c in value):
                raise ProfileError(f"{where}: key 'scope.channels' expects a list of channel names, but got {value!r}")
            out[key] = list(value) if kind is list else value
    r.finish()
    if "channels" not in out:
        raise ProfileError(f"{where}: missing required key 'scope.channels'")
    return out


def from_dict(data: dict, where: str = "<profile>") -> Profile:
    from . import kinds

    r = _Reader(data, where)
    name = r.get("name", str)
    check_name(name, f"{where}: key 'name'")
    description = r.get("description", str, "")
    if len(description) > MAX_DESCRIPTION_CHARS:
        raise ProfileError(f"{where}: key 'description' has {len(description)} characters; at most {MAX_DESCRIPTION_CHARS}")
    duration = r.in_range("duration_s", r.get("duration_s", float), *DURATION_RANGE_S, "s")
    controller = r.get("controller", str, "cnftsmc")
    if controller not in CONTROLLERS:
        raise ProfileError(f"{where}: key 'controller' expects one of {', '.join(CONTROLLERS)}, but got '{controller}'")
    ref = _waveform(r.get("reference", dict), where, "reference", kinds.REFERENCE_PARAMS, _REFERENCE_DEFAULTS)
    load_table = r.get("load", dict, {"kind": "none"})
    load = _waveform(load_table, where, "load", kinds.LOAD_PARAMS, _LOAD_DEFAULTS)
    limits = parse_limits(r.get("limits", dict, {}), where)
    scope_table = r.get("scope", dict, None)
    r.finish()
    scope = None if scope_table is None else parse_scope(scope_table, where)
    return Profile(name, description, duration, controller, ref, load, limits, where, scope)


def to_toml(profile: Profile) -> str:
    """The profile as a TOML file that ``load`` reads back to an equal profile (for plans: the profile a
    step ran, with its overrides, is what its log attaches)."""
    from .toml_out import dumps

    data: dict = {"name": profile.name, "description": profile.description, "duration_s": float(profile.duration_s),
                  "controller": profile.controller,
                  "reference": {"kind": profile.reference.kind, **{k: float(v) for k, v in profile.reference.params.items()}},
                  "load": {"kind": profile.load.kind, **{k: float(v) for k, v in profile.load.params.items()}}}
    if profile.limits:
        data["limits"] = {m: {**{k: float(getattr(lim, k)) for k in ("min", "max") if getattr(lim, k) is not None},
                              **({"abs": True} if lim.abs else {})} for m, lim in profile.limits.items()}
    if profile.scope:
        data["scope"] = dict(profile.scope)
    return dumps(data)
