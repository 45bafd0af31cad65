"""The protobuf schemas of a run's MCAP file, built in code (no protoc): one message type per topic.

Protobuf, not JSON, because the MCAP tools decode protobuf into plottable fields (``rerun mcap
convert``, Foxglove). The telemetry messages take their fields from the host's sample types
(``drivers.telemetry``), so a field added there reaches the log without a second list.
"""

from __future__ import annotations

import functools

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from drivers.telemetry import EmaSample, LoadSample
from profiles.model import METRIC_NAMES

# the channels of drivers/ema_bench.dbc's ScopeChannels table, in code order (a test holds the two equal)
SCOPE_CHANNELS = ("i_q_a", "i_d_a", "i_q_ref_a", "u_q_v", "u_d_v", "theta_rad", "theta_s_rad", "omega_rad_s",
                  "ctrl_a", "ctrl_b")

PACKAGE = "ema_bench"
F = descriptor_pb2.FieldDescriptorProto
_TYPES = {"double": F.TYPE_DOUBLE, "int64": F.TYPE_INT64, "uint64": F.TYPE_UINT64, "uint32": F.TYPE_UINT32,
          "bool": F.TYPE_BOOL, "string": F.TYPE_STRING, "bytes": F.TYPE_BYTES}


def _sample_fields(sample_type) -> list[tuple[str, str]]:
    kinds = {"sample_counter": "uint64", "host_time_ns": "int64", "voltage_saturated": "uint32",
             "current_saturated": "uint32"}
    return [(name, kinds.get(name, "double")) for name in sample_type._fields]


MESSAGES: dict[str, list[tuple[str, str]]] = {
    # every raw frame of one bus over a few tens of ms: parallel arrays, one entry per frame
    "RawFrames": [("bus", "string"), ("is_rx", "repeated bool"), ("arbitration_id", "repeated uint32"),
                  ("data", "repeated bytes"), ("host_time_ns", "repeated int64"),
                  ("interface_time_ns", "repeated int64")],  # the CAN interface's clock; 0: none (serial, sent)
    "EmaTelemetry": _sample_fields(EmaSample),
    "LoadTelemetry": _sample_fields(LoadSample),
    "Event": [("source", "string"), ("kind", "string"), ("detail", "string"), ("state", "string"),
              ("host_time_ns", "int64"), ("t_s", "double")],  # t_s: device time (the source device's latest sample)
    "Command": [("device", "string"), ("message", "string"), ("signals", "string"), ("host_time_ns", "int64")],
    "Metrics": [(name, "double") for name in METRIC_NAMES] + [("passed", "bool"), ("end_cause", "string")],
    # one sample of the DSP's capture buffer (uploaded after the run): every scope channel, NaN where not captured
    "ScopeSample": [("sample_counter", "uint64"), ("t_s", "double"), ("host_time_ns", "int64")]
                   + [(name, "double") for name in SCOPE_CHANNELS],
}


@functools.cache
def message_classes() -> dict[str, type]:
    """name -> generated protobuf message class."""
    file = descriptor_pb2.FileDescriptorProto(name="ema_bench.proto", package=PACKAGE, syntax="proto3")
    for name, fields in MESSAGES.items():
        msg = file.message_type.add(name=name)
        for number, (field, kind) in enumerate(fields, start=1):
            repeated = kind.startswith("repeated ")
            msg.field.add(name=field, number=number, type=_TYPES[kind.removeprefix("repeated ")],
                          label=F.LABEL_REPEATED if repeated else F.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file)
    return {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.{name}"))
            for name in MESSAGES}
