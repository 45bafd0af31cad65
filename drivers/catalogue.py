"""The message catalogue: the DBC file, its node and message names, and the enumerations it defines.

``drivers/ema_bench.dbc`` is the one definition of the wire protocol (docs/protocol.md describes
it). Enumerations are built from the DBC's value descriptions and value tables (the reference kind,
the load kind and the controller code), and parameter indices from its parameter tables, so that no
second copy of a number lives in Python (profiles/ keeps the kinds' names, which it may not import from
here; tests/test_codec.py holds them equal to the DBC's tables). Each is built when first used.

What a running bench or device needs of the DBC (messages, signals, value descriptions and tables) is
:func:`summary`: cantools parses the file once, and the summary is kept beside it in ``__pycache__``
(drivers/dbc_summary.py), so that a process on the wire does not import cantools (and python-can,
which cantools imports) to start: a tenth of a second of every ``bench run`` and of its devices'
process. :func:`database` is the full cantools database, for the tools that want it.
"""

from __future__ import annotations

import enum
import functools
import math
import struct
from pathlib import Path

from . import dbc_summary

DBC_PATH = Path(__file__).resolve().parent / "ema_bench.dbc"

# Node numbers as carried by ABORT.abort_source, and the message-name prefix of each device.
NODE_HOST, NODE_EMA, NODE_LOAD_SIM = 0, 1, 2
PREFIX = {NODE_EMA: "EMA", NODE_LOAD_SIM: "LOAD"}

NO_DETAIL = 0xFFFF  # CMD_ACK.cmd_detail of an invalid_config when the profile, not a parameter, is at fault

# Telemetry frame D, one message per position controller (the name of its Controllers code): which one
# the EMA sends says which controller runs, and its two last signals are that controller's terms.
FRAME_D = {"cnftsmc": "EMA_TLM_D_SMC", "pid": "EMA_TLM_D_PID", "binv": "EMA_TLM_D_BINV"}


def f32(value: float) -> float:
    """``value`` as the devices hold it: IEEE-754 single precision, as every float32 signal and parameter
    (beyond float32's range: infinity, as the DSP's FPU rounds it)."""
    try:
        return struct.unpack("<f", struct.pack("<f", value))[0]
    except OverflowError:
        return math.copysign(math.inf, value)


@functools.cache
def database() -> "cantools.database.can.Database":
    """The DBC, loaded once per process (strict: overlapping signals are an error)."""
    import cantools  # here, not at import: a process that never touches the wire does not load it

    return cantools.database.load_file(str(DBC_PATH), strict=True)


@functools.cache
def summary() -> dbc_summary.Summary:
    """The DBC's messages, signals and tables, from its summary in ``__pycache__`` when that matches the file."""
    return dbc_summary.load(DBC_PATH, database)


def protocol_version() -> tuple[int, int]:
    """(major, minor) from the DBC's VERSION line, e.g. ``VERSION "ema-bench 1.0"``."""
    text = summary().version or ""
    major, _, minor = text.rpartition(" ")[2].partition(".")
    return int(major), int(minor)


def choices(message: str, signal: str) -> dict[int, str]:
    """A signal's value descriptions: code -> name."""
    return dict(summary().get_message_by_name(message).get_signal_by_name(signal).choices or {})


def table(name: str) -> dict[int, str]:
    """One of the DBC's value tables: code -> name."""
    return dict(summary().value_tables[name])


# Enumeration -> where the DBC defines it: a signal's value descriptions (message, signal), or a value
# table by name (the codes a float32 field carries: PROFILE_SET's profile_value for kind and controller).
SIGNAL_ENUMS = {
    "State": ("EMA_STATUS", "state"),
    "Fault": ("EMA_STATUS", "fault_code"),
    "StopCause": ("EMA_STATUS", "stop_cause"),
    "DeviceType": ("EMA_IDENTITY", "device_type"),
    "Command": ("EMA_COMMAND", "command"),
    "CommandStatus": ("EMA_CMD_ACK", "cmd_status"),
    "AccessStatus": ("EMA_PARAM_VALUE", "param_status"),
    "ParamOp": ("EMA_PARAM_VALUE", "param_op"),
    "ProfileField": ("EMA_PROFILE_SET", "profile_field"),
    "AbortReason": ("ABORT", "abort_reason"),
    "HostState": ("HOST_HEARTBEAT", "host_state"),
}
TABLE_ENUMS = {"ReferenceKind": "ReferenceKinds", "LoadKind": "LoadKinds", "Controller": "Controllers"}


@functools.cache
def _enum(name: str) -> type[enum.IntEnum]:
    codes = table(TABLE_ENUMS[name]) if name in TABLE_ENUMS else choices(*SIGNAL_ENUMS[name])
    return enum.IntEnum(name, {v.upper(): k for k, v in codes.items()}, module=__name__)


def enums() -> list[type[enum.IntEnum]]:
    """Every enumeration of signal values, in the order above (the value tables' are not among them)."""
    return [_enum(name) for name in SIGNAL_ENUMS]


def __getattr__(name: str):
    # The enumerations are built from the DBC when first used, not at import (which would parse the DBC
    # for every process that imports the drivers, ``bench --help`` included).
    if name in SIGNAL_ENUMS or name in TABLE_ENUMS:
        return _enum(name)
    if name == "PROFILE_PARAM_FIELDS":
        return _profile_param_fields()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@functools.cache
def _profile_param_fields() -> tuple:
    return tuple(f for f in _enum("ProfileField") if f.name.startswith("PARAM_"))


@functools.cache
def parameter_table(node: int) -> dict[str, int]:
    """Parameter name -> index for a device (the DBC's EmaParameters / LoadSimParameters tables)."""
    which = {NODE_EMA: "EmaParameters", NODE_LOAD_SIM: "LoadSimParameters"}[node]
    return {name: index for index, name in summary().value_tables[which].items()}


def message_name(node: int, suffix: str) -> str:
    """``message_name(NODE_EMA, "STATUS")`` -> ``"EMA_STATUS"``."""
    return f"{PREFIX[node]}_{suffix}"


def frame_id(name: str) -> int:
    return summary().get_message_by_name(name).frame_id


@functools.cache
def frame_lengths() -> dict[int, int]:
    """11-bit frame ID -> the data length its message defines: what a receiver accepts, and nothing else."""
    return {m.frame_id: m.length for m in summary().messages if not m.is_extended_frame}


@functools.cache
def extended_ids() -> frozenset[int]:
    """The 29-bit frame IDs the catalogue defines (none today): a CAN receiver ignores every other one."""
    return frozenset(m.frame_id for m in summary().messages if m.is_extended_frame)
