"""The compiled chunk decoder (bench/pbcolumns.py) against protobuf's own: the same arrays, bit for bit,
whatever the values; a schema it cannot read is left to the message path."""

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from bench import mcaplog
from bench.schemas import message_classes
from drivers.telemetry import EmaSample

TOPIC = "/ema/telemetry"
doubles = st.floats(allow_nan=True, allow_infinity=True, width=64)
u64 = st.integers(0, 2**64 - 1)
rows = st.lists(st.tuples(st.integers(0, 2**40), st.integers(-2**63, 2**63 - 1), st.lists(doubles, min_size=17, max_size=17),
                          st.integers(0, 1), st.integers(0, 2**32 - 1)), min_size=1, max_size=40)


def write(path, messages, cls, chunk_size=1024):
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_data_crcs=True)
        w.start(profile="ema-bench", library="test")
        channel = w.register_channel(TOPIC, "protobuf", register_schema(w, cls))
        for i, m in enumerate(messages):
            w.add_message(channel, i, m.SerializeToString(), i)
        w.finish()


def ema_messages(data):
    cls = message_classes()["EmaTelemetry"]
    out = []
    for counter, host_ns, values, vsat, csat in data:
        fields = dict(zip([f for f in EmaSample._fields if f not in ("sample_counter", "host_time_ns",
                                                                          "voltage_saturated", "current_saturated")],
                          values))
        out.append(cls(sample_counter=counter, host_time_ns=host_ns, voltage_saturated=vsat, current_saturated=csat,
                       **fields))
    return out, cls


def same(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for name in a:
        assert a[name].dtype == b[name].dtype, name
        assert np.array_equal(a[name].view(np.uint64) if a[name].dtype == float else a[name],
                              b[name].view(np.uint64) if b[name].dtype == float else b[name]), name  # NaN, -0.0 too


@given(rows)
def test_columns_equal_protobufs_own_decoding(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("pb") / "t.mcap"
    messages, cls = ema_messages(data)
    write(path, messages, cls)  # small chunks: many per file, samples out of order across them
    by_columns = mcaplog.read(path, topics=set(), columns={TOPIC})
    by_messages = mcaplog.read(path, topics={TOPIC})
    assert TOPIC in by_columns.columns and not by_columns.messages.get(TOPIC)
    same(by_columns.telemetry(TOPIC), by_messages.telemetry(TOPIC))
    assert by_columns.counts == by_messages.counts and not by_columns.corruption


def test_a_schema_it_cannot_read_is_kept_as_messages(tmp_path):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    file = descriptor_pb2.FileDescriptorProto(name="old.proto", package="old", syntax="proto3")
    msg = file.message_type.add(name="EmaTelemetry")
    F = descriptor_pb2.FieldDescriptorProto
    for number, (name, kind) in enumerate((("sample_counter", F.TYPE_UINT64), ("t_s", F.TYPE_DOUBLE),
                                            ("offset", F.TYPE_SINT64)), start=1):
        msg.field.add(name=name, number=number, type=kind, label=F.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("old.EmaTelemetry"))
    write(tmp_path / "old.mcap", [cls(sample_counter=i, t_s=i / 1000, offset=-i) for i in (1, 0, 2)], cls)
    log = mcaplog.read(tmp_path / "old.mcap", topics=set(), columns={TOPIC})
    assert TOPIC not in log.columns and len(log.messages[TOPIC]) == 3
    data = log.telemetry(TOPIC)  # the same view through the message path
    assert data["sample_counter"].tolist() == [0, 1, 2] and math.isclose(data["t_s"][2], 0.002)
    assert data["offset"].tolist() == [0.0, -1.0, -2.0]


def test_a_run_replayed_from_columns_is_the_logged_run(tmp_path):
    """Through a whole log as bench run writes it: every topic counted, the telemetry equal to protobuf's."""
    from click.testing import CliRunner

    from bench.cli import cli

    res = CliRunner().invoke(cli, ["run", "multistep", "--duration", "1", "--json", "--output-dir", str(tmp_path)],
                             env={"RERUN_ANALYTICS": "0"})
    assert res.exit_code in (0, 1), res.output
    (path,) = tmp_path.glob("*.mcap")
    topics = {TOPIC, "/load_sim/telemetry"}
    by_columns = mcaplog.read(path, topics={"/events", "/metrics"}, columns=topics)
    by_messages = mcaplog.read(path, topics={"/events", "/metrics"} | topics)
    for topic in topics:
        same(by_columns.telemetry(topic), by_messages.telemetry(topic))
    assert by_columns.counts == by_messages.counts and by_columns.counts[TOPIC] == 1000
    assert [e.kind for e in by_columns.events()] == [e.kind for e in by_messages.events()]

    cut = tmp_path / "cut.mcap"  # as a killed writer leaves it: read up to the cut, both ways alike
    cut.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    by_columns = mcaplog.read(cut, topics={"/events"}, columns=topics)
    by_messages = mcaplog.read(cut, topics={"/events"} | topics)
    assert by_columns.truncated and by_messages.truncated
    for topic in topics:
        same(by_columns.telemetry(topic), by_messages.telemetry(topic))
    assert 0 < by_columns.counts[TOPIC] < 1000
