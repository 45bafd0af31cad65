"""The bench configuration: where the devices are, the bench's limits, where runs go.

Values come, in rising precedence, from the built-in default (the simulation backend: a virtual
EMA on python-can's in-process bus and a virtual load simulator on a pseudo-terminal), from
``bench.toml`` (``--config FILE``, else ``./bench.toml`` if present), from environment variables
(``EMA_BENCH_<SECTION>_<KEY>``, e.g. ``EMA_BENCH_LIMITS_TRAVEL_RAD=0.8``) and from CLI options.
Every value remembers where it came from, for ``bench config show``.
"""

from __future__ import annotations

import getpass
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from typing import TYPE_CHECKING

from .errors import BenchError

if TYPE_CHECKING:  # imported where used: the configuration loads without the drivers or the compiled waveforms
    from drivers.resources import TransportSpec
    from profiles.envelope import BenchLimits

BACKENDS = ("simulation", "hardware")
DEVICE_HOSTS = ("process", "thread")  # simulation: where the virtual devices run (bench/devices.py)
PTY = "pty"  # serial port value: a fresh pseudo-terminal (simulation backend only)

# dotted key: (type, default, help)
SCHEMA: dict[str, tuple[type, Any, str]] = {
    "backend.kind": (str, "simulation", "simulation: run the virtual devices; hardware: connect to real ones"),
    "backend.realtime": (bool, False, "simulation: pace the virtual devices to the wall clock"),
    "backend.devices": (str, "process", "simulation: the virtual devices in a process of their own (process),"
                        " or on threads of the bench's (thread)"),
    "ema.transport": (str, "serial", "can or serial"),
    "ema.interface": (str, "virtual", "python-can interface"),
    "ema.channel": (str, "ema-bench", "python-can channel"),
    "ema.bitrate": (int, 1_000_000, "CAN bitrate, bit/s"),
    "ema.fd": (bool, False, "CAN FD frames"),
    "ema.port": (str, PTY, "serial port (path, pyserial URL, or 'pty' in simulation)"),
    "ema.baudrate": (int, 921_600, "serial baud rate"),
    "load_sim.transport": (str, "can", "can or serial"),
    "load_sim.interface": (str, "virtual", "python-can interface"),
    "load_sim.channel": (str, "ema-bench", "python-can channel"),
    "load_sim.bitrate": (int, 1_000_000, "CAN bitrate, bit/s"),
    "load_sim.fd": (bool, False, "CAN FD frames"),
    "load_sim.port": (str, "", "serial port (path, pyserial URL, or 'pty' in simulation)"),
    "load_sim.baudrate": (int, 921_600, "serial baud rate"),
    "limits.travel_rad": (float, 1.2, "soft limit on |theta_s|, rad"),
    "limits.current_a": (float, 15.0, "soft limit on |i_q|, A (the drive clamps i_q* at 13 A; the DSP trips at 20 A)"),
    "limits.load_torque_nm": (float, 200.0, "soft limit on |load torque|, N·m"),
    "run.output_dir": (str, "runs", "folder for the MCAP files"),
    "run.telemetry_timeout_s": (float, 0.1, "abort when no telemetry arrives for this long, s"),
    "run.dropped_sample_budget": (int, 10, "abort when more samples than this are dropped in a run"),
    "run.operator": (str, "", "who runs the test (default: the login name)"),
}
ENV_PREFIX = "EMA_BENCH_"
# Declared ranges of the numeric keys (min, max), checked with the rest before anything is opened.
RANGES: dict[str, tuple[float, float]] = {
    "ema.bitrate": (10_000, 8_000_000), "load_sim.bitrate": (10_000, 8_000_000),
    "ema.baudrate": (300, 20_000_000), "load_sim.baudrate": (300, 20_000_000),
    "limits.travel_rad": (1e-3, 10.0), "limits.current_a": (1e-3, 1000.0), "limits.load_torque_nm": (1e-3, 1e4),
    "run.telemetry_timeout_s": (1e-3, 60.0), "run.dropped_sample_budget": (0, 1_000_000_000),
}
MAX_TEXT_CHARS = 1024  # a path, a channel or a name


@dataclass(frozen=True)
class BenchConfig:
    values: dict[str, Any]
    sources: dict[str, str]

    def __getitem__(self, key: str) -> Any:
        return self.values[key]

    @property
    def backend(self) -> str:
        return self.values["backend.kind"]

    @property
    def simulation(self) -> bool:
        return self.backend == "simulation"

    def transport(self, device: str) -> TransportSpec:
        from drivers.resources import TransportSpec

        v = self.values
        return TransportSpec(
            kind=v[f"{device}.transport"], interface=v[f"{device}.interface"], channel=v[f"{device}.channel"],
            bitrate=v[f"{device}.bitrate"], fd=v[f"{device}.fd"], port=v[f"{device}.port"],
            baudrate=v[f"{device}.baudrate"],
        )

    @property
    def limits(self) -> BenchLimits:
        from profiles.envelope import BenchLimits

        v = self.values
        return BenchLimits(v["limits.travel_rad"], v["limits.current_a"], v["limits.load_torque_nm"])

    @property
    def operator(self) -> str:
        return self.values["run.operator"] or _login()

    def as_toml(self) -> str:
        """The configuration in force, as a bench.toml would hold it."""
        lines, section = [], None
        for key, value in self.values.items():
            sec, name = key.split(".")
            if sec != section:
                lines += ["" if lines else None, f"[{sec}]"]
                section = sec
            lines.append(f"{name} = {_toml_value(value)}")
        return "\n".join(line for line in lines if line is not None) + "\n"


def __getattr__(name: str):
    """``BenchLimits`` as before (``from bench.config import BenchLimits``), loaded only when asked for."""
    if name == "BenchLimits":
        from profiles.envelope import BenchLimits

        return BenchLimits
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _login() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "unknown"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(value)


def _coerce(key: str, value: Any, where: str) -> Any:
    kind = SCHEMA[key][0]
    if isinstance(value, str) and kind is not str:  # environment variables and CLI text
        text = value.strip()
        try:
            if kind is bool:
                if text.lower() not in ("1", "0", "true", "false", "yes", "no"):
                    raise ValueError
                value = text.lower() in ("1", "true", "yes")
            else:
                value = kind(text)
        except ValueError:
            raise BenchError(f"{where}: '{key}' expects {_name(kind)}, but got '{value}'") from None
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
        raise BenchError(f"{where}: '{key}' expects {_name(kind)}, but got {value!r}")
    return value


def _name(kind: type) -> str:
    return {str: "a string", int: "an integer", float: "a number", bool: "true or false"}[kind]


def load_config(path: str | os.PathLike | None = None, env: Mapping[str, str] | None = None,
                overrides: Mapping[str, Any] | None = None) -> BenchConfig:
    """Defaults <- bench.toml <- environment <- ``overrides`` (dotted keys, e.g. CLI options)."""
    env = os.environ if env is None else env
    values = {k: spec[1] for k, spec in SCHEMA.items()}
    sources = {k: "default" for k in SCHEMA}
    file = Path(path) if path is not None else (Path("bench.toml") if Path("bench.toml").is_file() else None)
    if file is not None:
        for key, value in _read_toml(file).items():
            values[key] = _coerce(key, value, str(file))
            sources[key] = str(file)
    for key in SCHEMA:
        name = ENV_PREFIX + key.replace(".", "_").upper()
        if name in env:
            values[key] = _coerce(key, env[name], f"environment {name}")
            sources[key] = f"environment {name}"
    for key, value in (overrides or {}).items():
        if value is None:
            continue
        if key not in SCHEMA:
            raise BenchError(f"unknown configuration key '{key}'; valid keys: {', '.join(SCHEMA)}")
        values[key] = _coerce(key, value, "command line")
        sources[key] = "command line"
    config = BenchConfig(values, sources)
    _validate(config)
    return config


def _read_toml(file: Path) -> dict[str, Any]:
    from profiles.model import read_toml

    if not file.exists():
        raise BenchError(f"{file}: no such configuration file; give an existing bench.toml to --config")
    data = read_toml(file, BenchError)
    flat = {}
    sections = sorted({k.split(".")[0] for k in SCHEMA})
    for section, table in data.items():
        if section not in sections or not isinstance(table, dict):
            raise BenchError(f"{file}: unknown section '{section}'; valid sections: {', '.join(sections)}")
        for name, value in table.items():
            key = f"{section}.{name}"
            if key not in SCHEMA:
                valid = ", ".join(k.split(".")[1] for k in SCHEMA if k.startswith(section + "."))
                raise BenchError(f"{file}: unknown key '{key}'; valid keys in [{section}]: {valid}")
            flat[key] = value
    return flat


def _validate(config: BenchConfig) -> None:
    v, s = config.values, config.sources
    if v["backend.kind"] not in BACKENDS:
        raise BenchError(f"{s['backend.kind']}: 'backend.kind' expects one of {', '.join(BACKENDS)}, but got '{v['backend.kind']}'")
    if v["backend.devices"] not in DEVICE_HOSTS:
        raise BenchError(f"{s['backend.devices']}: 'backend.devices' expects one of {', '.join(DEVICE_HOSTS)},"
                         f" but got '{v['backend.devices']}'")
    for device in ("ema", "load_sim"):
        key = f"{device}.transport"
        if v[key] not in ("can", "serial"):
            raise BenchError(f"{s[key]}: '{key}' expects can or serial, but got '{v[key]}'")
        if v[key] == "serial" and not v[f"{device}.port"]:
            raise BenchError(f"'{device}.port' is empty: give the serial port of the {device} (or 'pty' in simulation)")
        if config.simulation:
            in_process = (v[key] == "can" and v[f"{device}.interface"] == "virtual") or (
                v[key] == "serial" and v[f"{device}.port"] == PTY)
            if not in_process:
                raise BenchError(
                    f"the simulation backend runs its devices on media of its own (python-can 'virtual' or a 'pty'); "
                    f"{device} is configured on {config.transport(device).describe()}: set backend.kind = \"hardware\""
                    " (for bench sim-device in another process too)")
        elif v[key] == "serial" and v[f"{device}.port"] == PTY:
            raise BenchError(f"'{device}.port' = 'pty' needs the simulation backend; give the device's serial port")
    for key, (lo, hi) in RANGES.items():
        if not lo <= v[key] <= hi:  # also refuses nan
            raise BenchError(f"{s[key]}: '{key}' must be in [{lo:g}, {hi:g}], but got {v[key]!r}")
    for key, value in v.items():
        if isinstance(value, str) and (len(value) > MAX_TEXT_CHARS or not value.isprintable()):
            raise BenchError(f"{s[key]}: '{key}' must be printable text of at most {MAX_TEXT_CHARS} characters,"
                             f" but got {value[:40]!r}{'...' if len(value) > 40 else ''}")
