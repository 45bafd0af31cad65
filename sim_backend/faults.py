"""Fault plans: faults the virtual devices and their transports carry out at given device times, so that
the host's reaction to each can be rehearsed (``bench run PROFILE --inject PLAN.toml``) and tested.

A plan is a TOML file of ``[[fault]]`` tables, each with ``kind``, ``at_s`` (device time since START)
and the kind's own fields (``KINDS``). The virtual EMA's run loop applies each fault when its clock
reaches ``at_s`` (:class:`Injector`); ``disk_full`` is carried out by the run's log writer.
"""

from __future__ import annotations

import math
import random
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from drivers.catalogue import Fault as FaultCode
from profiles.model import read_text

from .errors import SimError

# kind -> {field: (type, default or None if required, lower bound, upper bound)}; what each does in Injector
KINDS: dict[str, dict[str, tuple]] = {
    "drop_telemetry": {"samples": (int, None, 1, 10**6)},  # the EMA leaves out N whole samples
    "stall_telemetry": {"duration_s": (float, None, 1e-3, 3600.0)},  # the EMA sends nothing for a while
    "corrupt_serial": {"rate": (float, None, 1e-6, 1.0), "duration_s": (float, 3600.0, 1e-3, 3600.0)},
    "can_error_frames": {"count": (int, None, 1, 10**5)},  # error frames on the load simulator's bus
    "bus_off": {},  # the load simulator's CAN node leaves the bus: it neither sends nor hears
    "device_reset": {"device": (str, "ema", None, None)},  # the device reboots: idle, boot counter + 1
    "device_fault": {"device": (str, "ema", None, None), "code": (str, None, None, None)},
    "torque_runaway": {"rate_nm_per_s": (float, None, 1.0, 1e6)},  # the load's torque grows without bound
    "serial_vanish": {},  # the EMA's serial port disappears (a USB adapter pulled)
    "disk_full": {},  # the log's disk fills: the next write fails with ENOSPC
    # kill -9 at a known sample (benchmarks/kill9.py): the bench's process group, or the bench alone
    "kill": {"target": (str, "group", None, None)},
}
DEVICES = ("ema", "load_sim")
TARGETS = ("group", "bench")  # kill: every process of the bench's group, or the bench's own process
CODES = tuple(c.name.lower() for c in FaultCode if c != FaultCode.NONE)
MAX_FAULTS = 100


@dataclass(frozen=True)
class PlannedFault:
    kind: str
    at_s: float
    args: dict = field(default_factory=dict)

    def describe(self) -> str:
        extra = ", ".join(f"{k}={v}" for k, v in self.args.items())
        return f"{self.kind} at {self.at_s:g} s" + (f" ({extra})" if extra else "")


@dataclass(frozen=True)
class FaultPlan:
    faults: tuple[PlannedFault, ...]
    source: str = ""
    text: str = ""

    @property
    def disk_full_at_s(self) -> float | None:
        times = [f.at_s for f in self.faults if f.kind == "disk_full"]
        return min(times) if times else None

    @property
    def needs_serial(self) -> bool:
        return any(f.kind in ("corrupt_serial", "serial_vanish") for f in self.faults)

    @property
    def needs_can(self) -> bool:
        return any(f.kind in ("can_error_frames", "bus_off") for f in self.faults)


def load(path: str | Path) -> FaultPlan:
    """Read and check a plan; a SimError names the first problem in one line."""
    path = Path(path)
    text = read_text(path, SimError)  # the profiles' bounded reader: a small UTF-8 file, or one line saying why not
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SimError(f"fault plan '{path}' is not valid TOML: {str(err).splitlines()[0]}") from err
    except RecursionError as err:  # tomllib recurses once per nesting level
        raise SimError(f"fault plan '{path}': tables or arrays nested too deeply to be a fault plan") from err
    return parse(data, str(path), text)


def parse(data: dict, source: str = "", text: str = "") -> FaultPlan:
    where = f"fault plan '{source}'" if source else "fault plan"
    unknown = set(data) - {"fault"}
    if unknown:
        raise SimError(f"{where}: expected only [[fault]] tables, but got '{sorted(unknown)[0]}'")
    entries = data.get("fault", [])
    if not isinstance(entries, list) or not entries or not all(isinstance(e, dict) for e in entries):
        raise SimError(f"{where}: expected one or more [[fault]] tables")
    if len(entries) > MAX_FAULTS:
        raise SimError(f"{where}: expected at most {MAX_FAULTS} faults, but got {len(entries)}")
    faults = [_fault(e, f"{where}, fault {i + 1}") for i, e in enumerate(entries)]
    return FaultPlan(tuple(sorted(faults, key=lambda f: f.at_s)), source, text)


def _fault(entry: dict, where: str) -> PlannedFault:
    kind = entry.get("kind")
    if kind not in KINDS:
        raise SimError(f"{where}: expected kind one of {', '.join(KINDS)}, but got {kind!r}")
    spec = KINDS[kind]
    extra = set(entry) - {"kind", "at_s"} - set(spec)
    if extra:
        raise SimError(f"{where} ({kind}): unknown field '{sorted(extra)[0]}'; fields: at_s, {', '.join(spec) or 'none'}")
    at_s = _number(entry.get("at_s"), float, 0.0, 1e6, f"{where} ({kind}): at_s")
    args = {}
    for name, (kind_of, default, lo, hi) in spec.items():
        value = entry.get(name, default)
        if value is None:
            raise SimError(f"{where} ({kind}): field '{name}' is required")
        if kind_of is str:
            choices = {"code": CODES, "target": TARGETS}.get(name, DEVICES)
            if value not in choices:
                raise SimError(f"{where} ({kind}): expected {name} one of {', '.join(choices)}, but got {value!r}")
            args[name] = value
        else:
            args[name] = _number(value, kind_of, lo, hi, f"{where} ({kind}): {name}")
    return PlannedFault(kind, at_s, args)


def _number(value, kind_of, lo: float, hi: float, what: str):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (kind_of is int and not isinstance(value, int)):
        raise SimError(f"{what}: expected {'an integer' if kind_of is int else 'a number'}, but got {value!r}")
    if not (math.isfinite(value) and lo <= value <= hi):
        raise SimError(f"{what}: expected {lo:g} to {hi:g}, but got {value!r}")
    return kind_of(value)


class Injector:
    """The plan's device faults, due by device time; the virtual EMA's run loop calls :meth:`due`."""

    def __init__(self, plan: FaultPlan | None):
        self.pending = [f for f in (plan.faults if plan else ()) if f.kind != "disk_full"]
        self.applied: list[tuple[float, PlannedFault]] = []
        self.drop_samples = 0  # whole samples still to leave out
        self.mute_until_s = -1.0
        self.runaway: tuple[float, float] | None = None  # (from device time, N·m per second)

    def due(self, t_s: float) -> list[PlannedFault]:
        out = []
        while self.pending and self.pending[0].at_s <= t_s:
            fault = self.pending.pop(0)
            self.applied.append((t_s, fault))
            out.append(fault)
        return out

    def muted(self, t_s: float) -> bool:
        return t_s < self.mute_until_s


class CorruptingPort:
    """A serial port whose written bytes are flipped at ``rate`` (one random bit each), until ``until``."""

    def __init__(self, port, rate: float, until, seed: int = 10):
        self._port, self._rate, self._until = port, rate, until
        self._rng = random.Random(seed)

    def write(self, data: bytes) -> int:
        if self._until():
            buf = bytearray(data)
            for i in range(len(buf)):
                if self._rng.random() < self._rate:
                    buf[i] ^= 1 << self._rng.randrange(8)
            data = bytes(buf)
        return self._port.write(data)

    def __getattr__(self, name):
        return getattr(self._port, name)
