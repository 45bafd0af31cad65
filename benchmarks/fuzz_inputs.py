"""The adversary's campaign against the bench's inputs: profile files, bench.toml and command lines.

hypothesis draws each input: a profile or bench.toml built from a valid one with values, keys and
bytes changed (edge and absurd numbers, NUL and path characters, non-UTF-8 bytes, deep nesting,
truncation), and a command line for ``bench sim``, ``profiles check``, ``config show``, the log
commands on a file that is not a log, and (rarely, since each one runs) ``bench run``. The commands
added since are drawn too: parameter files (``--params``), fault plans (``--inject``), ``--unit`` and
``--rig``, plan files (``bench plan``), study files (``bench sweep``, ``bench tune``), ``bench history``'s
options, ``validate``, ``identify`` and ``export --format mf4`` of a real log with drawn options, and
``dbc c-source``, each with output places that cannot be written (a missing folder, a file where a
folder should be, /dev/full). Values are
mostly drawn inside their declared ranges, ends included (where a computation breaks), and
otherwise anywhere (where validation does). Each input
goes through the CLI in this process, and the oracle holds it to the project's standard:

- no traceback (an exception other than SystemExit escaping the command) and no hang;
- exit 0 or 1 (judged), 2 (bad input: exactly one line on stderr, starting ``error:``; a long command,
  sweep, tune or plan, may have printed its progress before it), or 3 for ``bench run``, ``plan``,
  ``sweep`` and ``tune`` only (aborted or interrupted);
- ``bench run`` never writes outside ``--output-dir``.

    python benchmarks/fuzz_inputs.py [--inputs 10000] [--seed 1]

prints the inputs tried per command, the exit codes seen, the slowest input, and every finding
(the input and what was wrong); tests/test_fuzz_inputs.py runs a few hundred of the same in CI.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import math
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

MAX_SECONDS_PER_INPUT = 120  # a hang: the alarm ends the input and it is a finding

# --- numbers and strings an adversary tries

EDGE_FLOATS = [0.0, -0.0, 1e-9, 5e-324, 1e-45, 0.01, 0.05, 0.2, 1.0, 2.0, -1.0, 1000.0, 86_400.0, 86_400.5,
               1e5, 1e6, 1e9, 1e30, 3.5e38, 1e39, 1.8e308, math.nan, math.inf, -math.inf]
SHORT_FLOATS = st.floats(0.01, 0.3)  # valid and cheap: a run of this long simulates in milliseconds
NUMBERS = st.one_of(st.sampled_from(EDGE_FLOATS), SHORT_FLOATS, st.floats(allow_nan=True, allow_infinity=True),
                    st.integers(-2**70, 2**70))
NASTY_TEXT = ["", " ", "x/../../../../../ESCAPED", "../up", "/abs/path", "a\x00b", "\x07", "é", "名前", "\u202e",
              "x" * 65, "x" * 5000, "nan", "1e39", "CON", ".", "..", "-rf", "--help", "=", "a=b=c"]
TEXT = st.one_of(st.sampled_from(NASTY_TEXT), st.text(max_size=40))
NUMBER_TEXT = st.one_of(NUMBERS.map(repr), st.sampled_from(["1e9", "-1", "0x10", "1_000", "nan", "inf", "abc", "", "1e-9",
                                                             "0", "-0.0", "9" * 400]))


def toml_scalar(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(toml_scalar(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{_key(k)} = {toml_scalar(v)}" for k, v in value.items()) + " }"
    raise TypeError(value)


def toml_string(text: str) -> str:
    """A TOML basic string holding ``text`` exactly (escapes for everything outside printable ASCII)."""
    out = []
    for c in text:
        if c in '"\\':
            out.append("\\" + c)
        elif " " <= c <= "~":
            out.append(c)
        else:
            out.append(f"\\u{ord(c):04X}" if ord(c) < 0x10000 else f"\\U{ord(c):08X}")
    return '"' + "".join(out) + '"'


def _key(key: str) -> str:
    return key if key and all(c.isalnum() or c in "_-" for c in key) and key.isascii() else toml_string(key)


def to_toml(doc: dict) -> str:
    """Top-level scalars, then one [table] per dict value (a nested dict inline)."""
    lines = [f"{_key(k)} = {toml_scalar(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"[{_key(k)}]")
            lines += [f"{_key(kk)} = {toml_scalar(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


VALUES = st.one_of(NUMBERS, TEXT, st.booleans(), st.lists(NUMBERS, max_size=3), st.dictionaries(TEXT, NUMBERS, max_size=2))


# --- profiles

def _in_range(lo: float, hi: float):
    """Mostly a valid value (anywhere in the declared range, its ends included), sometimes any number:
    the valid extremes are where a computation breaks, the invalid ones where validation does."""
    inside = st.one_of(st.sampled_from([lo, hi]), st.floats(lo, hi))
    return st.one_of(inside, inside, inside, NUMBERS)


def _profile_value(name: str):
    from profiles.model import PARAM_RANGES

    lo, hi, _ = PARAM_RANGES[name]
    return _in_range(lo, hi)


def _reference_tables():
    from profiles import waveforms

    tables = []
    for kind, names in waveforms.REFERENCE_PARAMS.items():
        tables.append(st.fixed_dictionaries({"kind": st.just(kind)}, optional={n: _profile_value(n) for n in names}))
    return st.one_of(*tables)


def _load_tables():
    from profiles import waveforms

    return st.one_of(*[st.fixed_dictionaries({"kind": st.just(kind)}, optional={n: _profile_value(n) for n in names})
                       for kind, names in waveforms.LOAD_PARAMS.items()])


@st.composite
def profile_docs(draw) -> dict:
    from profiles.model import METRIC_NAMES

    doc = {
        "name": draw(st.one_of(*[st.sampled_from(["fuzz", "step", "a b", "p-1.2", "x" * 64])] * 3, TEXT)),
        "duration_s": draw(st.one_of(SHORT_FLOATS, SHORT_FLOATS, NUMBERS)),
        "controller": draw(st.sampled_from(["pid", "cnftsmc"] * 3 + ["lqr", ""])),
        "reference": draw(_reference_tables()),
        "load": draw(_load_tables()),
        "limits": {m: draw(st.fixed_dictionaries({}, optional={"min": NUMBERS, "max": NUMBERS, "abs": st.booleans()}))
                   for m in draw(st.lists(st.sampled_from(METRIC_NAMES + ("speed",)), max_size=3, unique=True))},
    }
    for key in draw(st.lists(st.sampled_from(list(doc)), max_size=2, unique=True)):  # drop a key or change its type
        if draw(st.booleans()):
            del doc[key]
        else:
            doc[key] = draw(VALUES)
    if draw(st.integers(0, 9)) == 0:
        doc[draw(TEXT)] = draw(VALUES)  # an unknown key
    return doc


@st.composite
def mangled(draw, text: str) -> bytes:
    """The bytes of a file, sometimes damaged as a disk, an editor or an adversary would."""
    data = text.encode()
    how = draw(st.sampled_from(["keep"] * 6 + ["truncate", "flip", "insert", "nest", "bom", "latin1"]))
    if how == "truncate" and data:
        data = data[:draw(st.integers(0, len(data) - 1))]
    elif how == "flip" and data:
        i = draw(st.integers(0, len(data) - 1))
        data = data[:i] + bytes([data[i] ^ (1 << draw(st.integers(0, 7)))]) + data[i + 1:]
    elif how == "insert":
        i = draw(st.integers(0, len(data)))
        data = data[:i] + draw(st.binary(min_size=1, max_size=8)) + data[i:]
    elif how == "nest":
        depth = draw(st.sampled_from([10, 100, 1000, 5000]))
        data = b"deep = " + b"[" * depth + b"]" * depth + b"\n" + data
    elif how == "bom":
        data = b"\xef\xbb\xbf" + data
    elif how == "latin1":
        data = text.replace('"', '"\xe9', 1).encode("latin-1", errors="replace")
    return data


# --- bench.toml

@st.composite
def bench_toml_docs(draw) -> dict:
    from bench.config import SCHEMA

    doc: dict[str, dict] = {}
    for key in draw(st.lists(st.sampled_from(sorted(SCHEMA)), max_size=4, unique=True)):
        section, name = key.split(".")
        kind = SCHEMA[key][0]
        typed = {str: TEXT, int: st.integers(-2**40, 2**40), float: NUMBERS, bool: st.booleans()}[kind]
        doc.setdefault(section, {})[name] = draw(st.one_of(typed, VALUES))
    if draw(st.integers(0, 9)) == 0:
        doc.setdefault(draw(st.sampled_from(["run", "limits", "nope"])), {})[draw(TEXT)] = draw(VALUES)
    # the simulation backend keeps its devices in this process: never aim it at real ports here
    doc.get("backend", {}).pop("kind", None)
    for device in ("ema", "load_sim"):
        doc.get(device, {}).pop("interface", None)
    return doc


# --- the files of the commands added since: parameter files, fault plans, plans, studies

def _param_values():
    from sim_backend.params import SimParams

    out = []
    for f in dataclasses.fields(SimParams):
        if "choices" in f.metadata:
            out.append(st.tuples(st.just(f.name), st.sampled_from(f.metadata["choices"] + ("nope",))))
        else:
            b = f.metadata["bounds"]
            out.append(st.tuples(st.just(f.name), _in_range(b.lo, b.hi).map(lambda v, i=b.integer: int(v) if i and
                                                                             math.isfinite(v) else v)))
    return st.one_of(*out, st.tuples(TEXT, VALUES))


@st.composite
def param_file_docs(draw) -> dict:
    """A parameter file as bench identify writes it ([set] NAME = VALUE), sometimes not one."""
    table = dict(draw(st.lists(_param_values(), max_size=4)))
    doc = {"set": table}
    if draw(st.integers(0, 7)) == 0:
        doc = {draw(st.sampled_from(["sets", "parameters", ""])): table}
    if draw(st.integers(0, 7)) == 0:
        doc["set"] = draw(VALUES)
    return doc


def _fault_tables():
    from sim_backend import faults

    kinds = [k for k in faults.KINDS if k != "kill"]

    def fields(kind):
        out = {}
        for name, (kind_of, default, lo, hi) in faults.KINDS[kind].items():
            if kind_of is str:
                choices = {"code": faults.CODES}.get(name, faults.DEVICES)
                out[name] = st.one_of(st.sampled_from(choices), TEXT)
            else:
                out[name] = _in_range(lo, hi).map(lambda v, k=kind_of: int(v) if k is int and math.isfinite(v) else v)
        return out

    return st.one_of(*[st.fixed_dictionaries({"kind": st.just(k), "at_s": st.one_of(st.floats(0.0, 0.15), NUMBERS)},
                                             optional=fields(k)) for k in kinds])


@st.composite
def fault_plan_docs(draw) -> dict:
    entries = draw(st.lists(_fault_tables(), min_size=0, max_size=3))
    doc: dict = {"fault": entries}
    if draw(st.integers(0, 9)) == 0:
        doc[draw(TEXT)] = draw(VALUES)
    return doc


def fault_plan_toml(doc: dict) -> str:
    """[[fault]] tables, one after the other (to_toml writes one table per key)."""
    lines = [f"{_key(k)} = {toml_scalar(v)}" for k, v in doc.items() if k != "fault"]
    for entry in doc.get("fault", []):
        lines.append("[[fault]]")
        lines += [f"{_key(k)} = {toml_scalar(v)}" for k, v in entry.items()]
    return "\n".join(lines) + "\n"


@st.composite
def plan_docs(draw) -> dict:
    """A plan of one or two short steps on built-in profiles (each step is a real bench run)."""
    steps = []
    for i in range(draw(st.integers(0, 2))):
        step = {"name": draw(st.one_of(st.sampled_from([f"s{i}", "step", "x/../y", ""]), TEXT)),
                "profile": draw(st.sampled_from(["step", "multistep", "nope", "../step"])),
                "duration_s": draw(st.one_of(st.floats(0.1, 0.3), NUMBERS))}
        if draw(st.booleans()):
            step["on_fail"] = draw(st.sampled_from(["continue", "stop", "nope"]))
        steps.append(step)
    doc = {"name": draw(st.one_of(st.just("fuzz"), TEXT)), "step": steps}
    if draw(st.booleans()):
        doc["unit"] = {"part_number": draw(st.one_of(st.just("EMA-30"), TEXT))}
    if draw(st.booleans()):
        doc["drift"] = {draw(st.sampled_from(["bandwidth_hz", "limit_cycle_rad", "nope"])): draw(NUMBERS)}
    return doc


def plan_toml(doc: dict) -> str:
    lines = [f"{_key(k)} = {toml_scalar(v)}" for k, v in doc.items() if not isinstance(v, (dict, list))]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"[{_key(k)}]")
            lines += [f"{_key(kk)} = {toml_scalar(vv)}" for kk, vv in v.items()]
    for step in doc.get("step", []):
        lines.append("[[step]]")
        lines += [f"{_key(k)} = {toml_scalar(v)}" for k, v in step.items()]
    return "\n".join(lines) + "\n"


@st.composite
def study_docs(draw, tune: bool) -> dict:
    """A small study (a few points or trials of a short profile), values and keys sometimes broken."""
    name = draw(st.sampled_from(["pid_pos_kp_per_s", "alpha_rad", "k_t_nm_per_rad", "nope"]))
    spread = draw(st.one_of(
        st.fixed_dictionaries({"distribution": st.just("relative"), "pct": st.one_of(st.floats(1, 30), NUMBERS)}),
        st.fixed_dictionaries({"min": NUMBERS, "max": NUMBERS}),
        st.fixed_dictionaries({"values": st.lists(NUMBERS, max_size=3)})))
    doc = {"name": draw(st.one_of(st.just("fuzz"), TEXT)), "seed": draw(st.one_of(st.integers(0, 99), NUMBERS)),
           "profiles": draw(st.one_of(st.just(["step"]), st.lists(st.sampled_from(["step", "nope", "../x"]), max_size=2))),
           "controllers": draw(st.sampled_from([["pid"], ["cnftsmc"], ["pid", "cnftsmc"], ["lqr"], []])),
           "duration_s": draw(st.one_of(st.floats(0.05, 0.2), NUMBERS)),
           "parameters": {name: spread}}
    if tune:
        doc["tune"] = {"trials": draw(st.one_of(st.integers(1, 2), NUMBERS)),
                       "objective": [{"metric": draw(st.sampled_from(["rms_error_rad", "overshoot_pct", "nope"]))}]}
    else:
        doc["sampling"] = {"method": draw(st.sampled_from(["grid", "random", "lhs", "montecarlo", "nope"])),
                           "points": draw(st.one_of(st.integers(1, 3), NUMBERS))}
    for key in draw(st.lists(st.sampled_from(list(doc)), max_size=1)):
        doc[key] = draw(VALUES)
    return doc


def _cheap_study(doc: dict) -> dict:
    """At most a few points of a short run: the campaign probes the input's checks, not the pool."""
    doc = dict(doc)
    if isinstance(doc.get("duration_s"), (int, float)) and not isinstance(doc["duration_s"], bool):
        doc["duration_s"] = _cheap(doc["duration_s"], 0.3)
    for table, key, most in (("sampling", "points", 4), ("tune", "trials", 2)):
        t = doc.get(table)
        if isinstance(t, dict) and isinstance(t.get(key), int) and not isinstance(t.get(key), bool) and most < t[key] <= 10**7:
            doc[table] = {**t, key: most}
    return doc


# places an output cannot go: no folder, a file where a folder should be, a full device
UNWRITABLE = ["{dir}/no-such-folder/sub", "/dev/full", "/dev/full/sub", "{dir}/work-file"]


# --- command lines

def _set_items():
    from sim_backend.params import SimParams

    def valued(f):
        if "choices" in f.metadata:
            return st.sampled_from(f.metadata["choices"] + ("nope",))
        bounds = f.metadata["bounds"]
        inside = _in_range(bounds.lo, bounds.hi)
        return st.one_of(inside.map(lambda v: repr(float(v)) if not bounds.integer else repr(v)), NUMBER_TEXT)

    known = [st.builds(lambda v, n=f.name: f"{n}={v}", valued(f)) for f in dataclasses.fields(SimParams)]
    return st.one_of(*known, st.builds(lambda n, v: f"{n}={v}", TEXT, NUMBER_TEXT))


@st.composite
def sim_args(draw) -> list[str]:
    args = []
    if draw(st.booleans()):
        args += ["--duration", draw(st.one_of(SHORT_FLOATS.map(repr), NUMBER_TEXT))]
    if draw(st.booleans()):
        args += ["--sample-rate-hz", draw(st.one_of(st.sampled_from(["1000", "100", "10000", "5000", "3", "0"]),
                                                   NUMBER_TEXT))]
    for item in draw(st.lists(_set_items(), max_size=3)):
        args += ["--set", item]
    if draw(st.booleans()):
        args += ["--controller", draw(st.sampled_from(["pid", "cnftsmc", "lqr"]))]
    if draw(st.booleans()):
        args.append("--json")
    return args


def _cheap(value, limit_s: float):
    """A duration that would run for long (valid, but minutes of work) becomes a short one: the campaign
    probes validation, not stamina; the cost bounds are probed by the refused sizes (86 400 s and up)."""
    try:
        number = float(value)
    except (TypeError, ValueError, OverflowError):
        return value
    if limit_s < number <= 86_400.0:
        return type(value)(0.2) if not isinstance(value, str) else "0.2"
    return value


@dataclasses.dataclass
class Case:
    """One input: a command line, and the files it names (written fresh into a scratch folder)."""

    command: str
    args: list[str]
    files: dict[str, bytes]

    def describe(self) -> str:
        files = {k: v[:200] for k, v in self.files.items()}
        return f"bench {' '.join(self.args)}  files={files!r}"


BUILTINS = ["step", "sinusoid", "multistep", "triangle", "chirp"]


@st.composite
def cases(draw, run_share: int = 100) -> Case:
    """``run_share``: one input in this many is a ``bench run`` (each one really runs)."""
    # hypothesis leans towards small integers: the run is the largest, so that it stays rare (and the
    # fault plans, each of which may run, and the plans, each step of which runs, rarer than the rest)
    roll = draw(st.integers(0, 4 * run_share - 1))
    if roll >= 4 * run_share - 4:
        what = "run"
    elif roll >= 4 * run_share - 14:
        what = "inject"
    elif roll == 4 * run_share - 15:
        what = "plan"
    else:
        what = draw(st.sampled_from(["sim"] * 4 + ["check"] * 3 + ["config", "logs", "params", "params", "history",
                                                                   "dbc", "model", "study"]))
    files: dict[str, bytes] = {}
    if what in ("params", "inject", "plan", "history", "dbc", "model", "study"):
        return draw(new_command_cases(what))
    limit_s = 2.0 if what == "run" else 1000.0  # a run takes real seconds; bench sim 100x less
    if what in ("sim", "check", "run"):
        if draw(st.integers(0, 3)) == 0:
            profile = draw(st.sampled_from(BUILTINS + ["nope", "../step"]))
        else:
            doc = draw(profile_docs())
            if "duration_s" in doc and what != "check":
                doc["duration_s"] = _cheap(doc["duration_s"], limit_s)
            files["p.toml"] = draw(mangled(to_toml(doc)))
            profile = "{dir}/p.toml"
        if what == "sim":
            args = draw(sim_args())
            if "--duration" in args:
                i = args.index("--duration") + 1
                args[i] = _cheap(args[i], limit_s)
            return Case("sim", ["sim", profile, *args], files)
        if what == "check":
            extra = [arg for item in draw(st.lists(_set_items(), max_size=2)) for arg in ("--set", item)]
            return Case("check", ["profiles", "check", profile, *extra, *draw(st.sampled_from([[], ["--json"]]))], files)
        args = ["run", profile, "--output-dir", "{dir}/runs", "--json"]
        if draw(st.booleans()):
            args += ["--duration", _cheap(draw(st.one_of(SHORT_FLOATS.map(repr), NUMBER_TEXT)), limit_s)]
        for item in draw(st.lists(_set_items(), max_size=2)):
            args += ["--set", item]
        if draw(st.integers(0, 3)) == 0:
            args += ["--rerun", draw(st.sampled_from(["serve:99999", "serve:0", "serve:x", "bogus", "connect:", "off"]))]
        return Case("run", args, files)
    if what == "config":
        files["bench.toml"] = draw(mangled(to_toml(draw(bench_toml_docs()))))
        return Case("config", ["config", "show", "--config", "{dir}/bench.toml", *draw(st.sampled_from([[], ["--toml"]]))],
                    files)
    files["run.mcap"] = draw(st.one_of(st.binary(max_size=64), st.just(b"\x89MCAP0\r\n"), st.just(b"\xff" * 32)))
    command = draw(st.sampled_from([["report", "{dir}/run.mcap", "--out", "{dir}/out"],
                                    ["export", "{dir}/run.mcap", "--format", "csv", "-o", "/dev/full"],
                                    ["compare", "{dir}/run.mcap", "{dir}/run.mcap", "--out", "{dir}/out"]]))
    return Case("logs", command, files)


def _place(draw, name: str) -> str:
    """Where an output goes: mostly the scratch folder, sometimes a place it cannot be written."""
    if draw(st.integers(0, 2)) == 0:
        return draw(st.sampled_from(UNWRITABLE)) + "/" + name
    return "{dir}/out/" + name


@st.composite
def new_command_cases(draw, what: str) -> Case:
    files: dict[str, bytes] = {"work-file": b"a file where a folder is expected\n"}
    if what == "params":
        files["params.toml"] = draw(mangled(to_toml(draw(param_file_docs()))))
        command = draw(st.sampled_from(["sim", "validate"]))
        if command == "sim":
            args = ["sim", draw(st.sampled_from(["step", "multistep"])), "--params", "{dir}/params.toml",
                    "--duration", "0.2"]
        else:
            args = ["validate", "{log}", "--params", "{dir}/params.toml", "--out", "{dir}/out"]
        return Case("params", args + draw(st.sampled_from([[], ["--json"]])), files)
    if what == "inject":
        files["plan.toml"] = draw(mangled(fault_plan_toml(draw(fault_plan_docs()))))
        args = ["run", "step", "--inject", "{dir}/plan.toml", "--duration", "0.2", "--output-dir", "{dir}/runs", "--json"]
        if draw(st.booleans()):
            args += ["--unit", draw(st.one_of(st.sampled_from(["serial=U1", "batch=B-7", "part_number=EMA-30"]),
                                               TEXT.map(lambda t: f"serial={t}"), TEXT))]
        for item in draw(st.lists(_set_items(), max_size=1)):
            args += ["--rig", item]
        return Case("inject", args, files)
    if what == "plan":
        files["plan.toml"] = draw(mangled(plan_toml(draw(plan_docs()))))
        args = ["plan", draw(st.sampled_from(["{dir}/plan.toml"] * 4 + ["nope"])), "--unit",
                draw(st.one_of(st.just("U1"), TEXT)), "--fast", "--output-dir", "{dir}/runs", "--json"]
        for item in draw(st.lists(_set_items(), max_size=1)):
            args += ["--rig", item]
        return Case("plan", args, files)
    if what == "history":
        args = draw(st.sampled_from([["history", "--dir", "{dir}"], ["history", "index", "{dir}"],
                                     ["history", "index", "{dir}", "--dir", draw(st.sampled_from(UNWRITABLE))]]))
        if args[1] != "index":
            for option in draw(st.lists(st.sampled_from(["--unit", "--profile", "--since", "--plot", "--tolerance"]),
                                        max_size=3, unique=True)):
                args += [option, draw(st.one_of(NUMBER_TEXT, TEXT, st.sampled_from(["2026-12-01", "settling_time_s"])))]
            args += draw(st.sampled_from([[], ["--json"]]))
        return Case("history", args, files)
    if what == "dbc":
        out = draw(st.sampled_from(["{dir}/out", "{dir}"] + UNWRITABLE))
        if draw(st.booleans()):
            files["out/ema_bench.h"] = draw(st.binary(max_size=64))
        return Case("dbc", ["dbc", "c-source", out, *draw(st.sampled_from([[], ["--check"]]))], files)
    if what == "model":
        command = draw(st.sampled_from(["validate", "identify", "export"]))
        if command == "validate":
            args = ["validate", "{log}", "--out", _place(draw, "v")]
            for item in draw(st.lists(_set_items(), max_size=2)):
                args += ["--set", item]
        elif command == "identify":
            names = draw(st.lists(st.sampled_from(["alpha_rad", "b_motor_nms_per_rad", "nope", "", "gear_ratio"]),
                                  min_size=1, max_size=2))
            args = ["identify", "{log}", "--fit", ",".join(names), "--out", _place(draw, "i.toml")]
        else:
            args = ["export", "{log}", "--format", "mf4", "-o", _place(draw, "o.mf4")]
        return Case("model", args + draw(st.sampled_from([[], ["--json"]]))[: 0 if command == "export" else 1], files)
    tune = draw(st.booleans())
    files["s.toml"] = draw(mangled(to_toml(_cheap_study(draw(study_docs(tune))))))
    if tune:
        args = ["tune", "{dir}/s.toml", "--workers", "0", "--out", _place(draw, "t.parquet"), "--force"]
        if draw(st.booleans()):
            args += ["--best", _place(draw, "b.toml")]
    else:
        args = draw(st.sampled_from([["sweep", "run", "{dir}/s.toml", "--workers", "0", "--force",
                                      "--out", _place(draw, "t.parquet")],
                                     ["sweep", "report", "{dir}/work-file", "--out", "{dir}/out"]]))
    return Case("study", args, files)


# --- the oracle

@dataclasses.dataclass
class Outcome:
    command: str
    exit_code: int | None
    seconds: float
    finding: str | None  # what was wrong, or None
    case: str = ""


LONG_COMMANDS = ("run", "inject", "plan", "study")  # these may be aborted or interrupted: exit 3


class Hang(BaseException):
    """Raised by the alarm; a BaseException, so that no ``except Exception`` in the bench can swallow it."""


def _alarm(signum, frame):
    raise Hang()


_LOG: list[str] = []  # one real run's log for validate, identify and export, made on first use


def real_log() -> str:
    if not _LOG:
        from click.testing import CliRunner

        from bench.cli import cli

        folder = tempfile.mkdtemp(prefix="fuzz-log-")
        res = CliRunner().invoke(cli, ["run", "step", "--duration", "1", "--fast", "--output-dir", folder, "--json"],
                                 env={"RERUN_ANALYTICS": "0"})
        _LOG.append(json.loads(res.stdout)["mcap"])
    return _LOG[0]


def _kills(plan: Path) -> bool:
    """Whether a fault plan would SIGKILL the process (the ``kill`` kind): never run here, it would end the campaign."""
    from sim_backend import faults

    try:
        return any(f.kind == "kill" for f in faults.load(plan).faults)
    except Exception:  # noqa: BLE001 - a plan that does not load is refused by the bench, which is what is probed
        return False


def check(case: Case) -> Outcome:
    from click.testing import CliRunner

    from bench.cli import cli

    with tempfile.TemporaryDirectory(prefix="fuzz-") as scratch:
        root = Path(scratch)
        work = root / "work"
        work.mkdir()
        for name, data in case.files.items():
            (work / name).parent.mkdir(parents=True, exist_ok=True)
            (work / name).write_bytes(data)
        if case.command == "inject" and _kills(work / "plan.toml"):
            return Outcome(case.command, None, 0.0, None)
        log = real_log() if any("{log}" in a for a in case.args) else ""
        args = [a.replace("{dir}", str(work)).replace("{log}", log) for a in case.args]
        previous = signal.signal(signal.SIGALRM, _alarm)
        signal.alarm(MAX_SECONDS_PER_INPUT)
        start = time.perf_counter()
        try:
            res = CliRunner().invoke(cli, args, env={"RERUN_ANALYTICS": "0"})
        except Hang:
            return Outcome(case.command, None, time.perf_counter() - start, f"no answer in {MAX_SECONDS_PER_INPUT} s")
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, previous)
        seconds = time.perf_counter() - start
        finding = _judge(case, res, work)
        return Outcome(case.command, res.exit_code, seconds, finding)


def _judge(case: Case, res, work: Path) -> str | None:
    if isinstance(res.exception, Hang):
        return f"no answer in {MAX_SECONDS_PER_INPUT} s"
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        return f"traceback: {type(res.exception).__name__}: {res.exception}"
    if "Traceback (most recent call last)" in res.output:
        return "a traceback was printed"
    allowed = (0, 1, 2, 3) if case.command in LONG_COMMANDS else (0, 1, 2)
    if res.exit_code not in allowed:
        return f"exit code {res.exit_code}: {res.output[-300:]!r}"
    if res.exit_code == 2:
        lines = res.stderr.strip().splitlines()
        if case.command in ("plan", "study"):  # progress may come first; the error is the one last line
            errors = [line for line in lines if line.startswith("error: ")]
            if len(errors) != 1 or lines[-1] != errors[0]:
                return f"bad input not one error line at the end of stderr: {res.stderr[-300:]!r}"
        elif len(lines) != 1 or not lines[0].startswith("error: "):
            return f"bad input not one line on stderr: {res.stderr[-300:]!r}"
    if case.command in ("run", "inject") and res.exit_code in (0, 1, 3):
        log = Path(json.loads(res.stdout)["mcap"])
        if log.parent != work / "runs":
            return f"the log went to {log}, not into --output-dir"
    return None


# --- the campaign

def campaign(n_inputs: int, seed_value: int, run_share: int = 100) -> list[Outcome]:
    outcomes: list[Outcome] = []

    @settings(max_examples=n_inputs, database=None, deadline=None, derandomize=False,
              suppress_health_check=list(HealthCheck), phases=["generate"])
    @given(cases(run_share))
    def one(case: Case) -> None:
        outcome = check(case)
        outcome.case = case.describe()
        outcomes.append(outcome)
        if outcome.finding:  # at once: a long campaign's findings are worth having before its end
            print(f"finding [{outcome.command}] {outcome.finding}  <- {outcome.case[:400]}", file=sys.stderr, flush=True)
        if len(outcomes) % 250 == 0:
            print(f"{len(outcomes)} inputs, {sum(1 for o in outcomes if o.finding)} findings", file=sys.stderr, flush=True)

    try:
        seed(seed_value)(one)()  # a campaign is reproducible from its seed
    except KeyboardInterrupt:  # Ctrl-C (or SIGINT from a time limit): the inputs tried so far are the result
        print(f"stopped after {len(outcomes)} inputs", file=sys.stderr)
    return outcomes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--inputs", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--run-share", type=int, default=100, help="one input in this many is a bench run")
    args = ap.parse_args()
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    start = time.perf_counter()
    outcomes = campaign(args.inputs, args.seed, args.run_share)
    wall = time.perf_counter() - start
    by_command = collections.Counter(o.command for o in outcomes)
    codes = collections.Counter((o.command, o.exit_code) for o in outcomes)
    findings = [o for o in outcomes if o.finding]
    slowest = max(outcomes, key=lambda o: o.seconds)
    print(f"inputs: {len(outcomes)} in {wall:.1f} s (seed {args.seed})")
    print(f"{'command':8} {'inputs':>7}  exit codes")
    for command, n in sorted(by_command.items()):
        seen = ", ".join(f"{c}: {k}" for (cmd, c), k in sorted(codes.items(), key=lambda i: str(i[0])) if cmd == command)
        print(f"{command:8} {n:7d}  {seen}")
    print(f"slowest input: {slowest.seconds:.2f} s, exit {slowest.exit_code}: {slowest.case[:300]}")
    print(f"findings: {len(findings)}")
    for o in findings[:50]:
        print(f"  - [{o.command}] {o.finding}  <- {o.case[:400]}")


if __name__ == "__main__":
    main()
