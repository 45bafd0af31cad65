"""The protobuf schemas of a run's MCAP file, built in code (no protoc): one message type per topic,
and for the EMA's telemetry and scope one per controller, whose two terms carry frame D's names.

Protobuf, not JSON, because the MCAP tools decode protobuf into plottable fields (``rerun mcap
convert``, Foxglove). The telemetry messages take their fields from the host's sample types
(``drivers.telemetry``), so a field added there reaches the log without a second list.

The controller's two telemetry terms are ``ctrl_a`` and ``ctrl_b`` on the wire's side of the host
(:class:`drivers.telemetry.EmaSample`, the listeners, a run read back into arrays); in the log they
are named as frame D names them for the run's controller (``s1_rad`` for the CNFTSMC,
``omega_ref_rad_s`` for the PID), in message types of their own (``EmaTelemetrySmc``, ...) with the same
field numbers, so a reader by number (bench/pbcolumns.py) reads every one of them alike. A log from
before (``EmaTelemetry`` with ``ctrl_a``, ``ctrl_b``) reads the same way: :func:`sample_names` turns
either into the generic names, :func:`logged_names` the generic names into the controller's.
"""

from __future__ import annotations

import functools

from drivers.catalogue import FRAME_D
from drivers.telemetry import EmaSample, LoadSample
from profiles.model import METRIC_NAMES

PACKAGE = "ema_bench"
TERMS = ("ctrl_a", "ctrl_b")  # EmaSample's names of the controller's two terms, whatever the controller


def term_names(controller: str | None) -> tuple[str, str]:
    """The controller's two terms as frame D names them (``("s1_rad", "s2_rad")``); ctrl_a, ctrl_b for a
    controller the catalogue does not know (a log that does not say)."""
    if controller not in FRAME_D:
        return TERMS
    from drivers.ema import controller_terms  # the DBC, loaded when first needed

    return controller_terms(controller)


def term_units(controller: str | None) -> tuple[str, str]:
    """The units of the controller's two terms, from frame D's signals; none for an unknown controller."""
    if controller not in FRAME_D:
        return "", ""
    from drivers.ema import controller_term_signals

    return tuple(s.unit for s in controller_term_signals(controller))


def logged_name(name: str, controller: str | None) -> str:
    """A field's name as the log and the user see it: ctrl_a, ctrl_b as frame D names them for
    ``controller`` (``s1_rad``); every other name as it is."""
    return term_names(controller)[TERMS.index(name)] if name in TERMS else name


def logged_names(columns: dict, controller: str | None) -> dict:
    """``columns`` (EmaSample's or the scope's names) under :func:`logged_name`, in the same order: what a
    user sees (CSV and MDF4 columns), for a log of either age."""
    return {logged_name(name, controller): values for name, values in columns.items()}


@functools.cache
def _generic() -> dict[str, str]:
    return {name: generic for controller in FRAME_D for name, generic in zip(term_names(controller), TERMS)}


def sample_names(columns: dict) -> dict:
    """Logged columns under EmaSample's (and the scope's) names: every controller's terms become ctrl_a,
    ctrl_b (their names are distinct, and a log holds one controller's). A log from before, already
    generic, is returned as it is."""
    if not any(name in _generic() for name in columns):
        return columns
    return {_generic().get(name, name): values for name, values in columns.items()}


def telemetry_type(controller: str | None) -> str:
    """The message type of ``/ema/telemetry`` for a run of ``controller``: ``EmaTelemetrySmc``, ...
    (frame D's suffix); the generic ``EmaTelemetry`` (as before) when the recorder was not told."""
    return "EmaTelemetry" + _suffix(controller)


def scope_type(controller: str | None) -> str:
    """The message type of ``/ema/scope``: ``ScopeSampleSmc``, ...; the generic ``ScopeSample`` when not told."""
    return "ScopeSample" + _suffix(controller)


def _suffix(controller: str | None) -> str:
    return FRAME_D[controller].rpartition("_")[2].title() if controller in FRAME_D else ""


@functools.cache
def scope_channels() -> tuple[str, ...]:
    """The channels of drivers/ema_bench.dbc's ScopeChannels table, in code order."""
    from drivers import scope

    codes = scope.channel_codes()
    return tuple(sorted(codes, key=codes.get))


def _sample_fields(sample_type, controller: str | None = None) -> list[tuple[str, str]]:
    kinds = {"sample_counter": "uint64", "host_time_ns": "int64", "voltage_saturated": "uint32",
             "current_saturated": "uint32"}
    return [(logged_name(name, controller), kinds.get(name, "double")) for name in sample_type._fields]


def _scope_fields(controller: str | None = None) -> list[tuple[str, str]]:
    # one sample of the DSP's capture buffer (uploaded after the run): every scope channel, NaN where not captured
    return ([("sample_counter", "uint64"), ("t_s", "double"), ("host_time_ns", "int64")]
            + [(logged_name(name, controller), "double") for name in scope_channels()])


@functools.cache
def messages() -> dict[str, list[tuple[str, str]]]:
    """Message type -> its fields (name, kind), numbered from 1 in this order."""
    out = {
        # every raw frame of one bus over a few tens of ms: parallel arrays, one entry per frame
        "RawFrames": [("bus", "string"), ("is_rx", "repeated bool"), ("arbitration_id", "repeated uint32"),
                      ("data", "repeated bytes"), ("host_time_ns", "repeated int64"),
                      ("interface_time_ns", "repeated int64")],  # the CAN interface's clock; 0: none (serial, sent)
        "LoadTelemetry": _sample_fields(LoadSample),
        "Event": [("source", "string"), ("kind", "string"), ("detail", "string"), ("state", "string"),
                  ("host_time_ns", "int64"), ("t_s", "double")],  # t_s: device time (the source device's latest sample)
        "Command": [("device", "string"), ("message", "string"), ("signals", "string"), ("host_time_ns", "int64")],
        "Metrics": [(name, "double") for name in METRIC_NAMES] + [("passed", "bool"), ("end_cause", "string")],
    }
    for controller in (None, *FRAME_D):
        out[telemetry_type(controller)] = _sample_fields(EmaSample, controller)
        out[scope_type(controller)] = _scope_fields(controller)
    return out


@functools.cache
def message_classes() -> dict[str, type]:
    """name -> generated protobuf message class."""
    # protobuf here, not at import: the names above serve the Rerun stream and the readers without it
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    F = descriptor_pb2.FieldDescriptorProto
    types = {"double": F.TYPE_DOUBLE, "int64": F.TYPE_INT64, "uint64": F.TYPE_UINT64, "uint32": F.TYPE_UINT32,
             "bool": F.TYPE_BOOL, "string": F.TYPE_STRING, "bytes": F.TYPE_BYTES}
    file = descriptor_pb2.FileDescriptorProto(name="ema_bench.proto", package=PACKAGE, syntax="proto3")
    for name, fields in messages().items():
        msg = file.message_type.add(name=name)
        for number, (field, kind) in enumerate(fields, start=1):
            repeated = kind.startswith("repeated ")
            msg.field.add(name=field, number=number, type=types[kind.removeprefix("repeated ")],
                          label=F.LABEL_REPEATED if repeated else F.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file)
    return {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.{name}"))
            for name in messages()}
