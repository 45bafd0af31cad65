"""The batch writer (bench/pbencode.py, bench/mcapbatch.py) against protobuf's and the mcap package's own:
each message the bytes ``SerializeToString`` gives, and a log the same file, byte for byte, as one written
a message at a time through ``Writer.add_message``; read back by the mcap reader with its CRCs checked."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from bench import mcapwriter, pbencode, schemas
from bench.mcapwriter import EMA_FIELDS, LOAD_FIELDS, McapSink
from drivers.telemetry import EmaSample, LoadSample

doubles = st.floats(allow_nan=True, allow_infinity=True, width=64)
ema_rows = st.lists(st.tuples(st.integers(0, 2**40), doubles, *[doubles] * 8, st.integers(0, 1), st.integers(0, 1),
                              *[doubles] * 4, st.integers(-2**63, 2**63 - 1)), min_size=1, max_size=30)


def _split(lay, rows, fields):
    columns = dict(zip(fields, zip(*rows)))
    return (np.array([columns[n] for n in lay.floats], np.float64).T.reshape(len(rows), -1),
            np.array([columns[n] for n in lay.ints], np.int64).T.reshape(len(rows), -1))


@settings(max_examples=200, deadline=None)
@given(ema_rows)
def test_each_message_is_protobufs_own_bytes(rows):
    cls = schemas.message_classes()["EmaTelemetry"]
    lay = pbencode.layout(cls)
    floats, ints = _split(lay, rows, EmaSample._fields)
    log = np.arange(len(rows), dtype=np.int64) * 7 + 2**62
    publish = np.arange(len(rows), dtype=np.int64) * 3
    data, starts = pbencode.records(lay, floats, ints, 3, log, publish)
    ends = list(starts[1:]) + [len(data)]
    for row, s, e, lt, pt in zip(rows, starts, ends, log, publish):
        record = data[s:e]
        assert record[0] == 0x05 and int.from_bytes(record[1:9], "little") == e - s - 9
        assert int.from_bytes(record[9:11], "little") == 3 and record[11:15] == b"\0\0\0\0"
        assert int.from_bytes(record[15:23], "little") == lt and int.from_bytes(record[23:31], "little") == pt
        assert record[31:] == cls(**dict(zip(EmaSample._fields, row))).SerializeToString()


def test_zero_and_negative_zero_as_protobuf_writes_them():
    cls = schemas.message_classes()["LoadTelemetry"]
    lay = pbencode.layout(cls)
    for row in [(0, 0.0, -0.0, 0.0, float("nan"), 0), (1, 1e-300, 0.0, -0.0, 0.0, -1)]:
        floats, ints = _split(lay, [row], LoadSample._fields)
        data, _ = pbencode.records(lay, floats, ints, 1, np.zeros(1, np.int64), np.zeros(1, np.int64))
        assert data[31:] == cls(**dict(zip(LoadSample._fields, row))).SerializeToString()


class OneByOne(McapSink):
    """The writer as it was: a protobuf message and an ``add_message`` per sample (the oracle)."""

    def _write_telemetry(self, topic, fields, samples):
        cls, names = self._type(topic)
        rows = samples if not isinstance(samples, dict) else list(zip(*(samples[f].tolist() for f in fields)))
        t_index, host_index = fields.index("t_s"), fields.index("host_time_ns")
        for row in rows:
            self._writer.add_message(self._channels[topic], row[host_index], cls(**dict(zip(names, row))).SerializeToString(),
                                     int(round(row[t_index] * 1e9)))
            self.messages_written += 1
        if self._chunk_t0_s is None:
            self._chunk_t0_s = rows[0][t_index]
        self._chunk_t1_s = max(self._chunk_t1_s, rows[-1][t_index])


def _batches(n=700, per=50):
    rng = np.random.default_rng(5)
    host0 = 1_797_000_000_000_000_000
    for a in range(0, n, per):
        k = np.arange(a, min(a + per, n))
        ema = [(int(c), c * 1e-3, *rng.normal(size=8).tolist(), int(c % 2), 0, *rng.normal(size=4).tolist(),
                host0 + int(c) * 997) for c in k]
        if a == 0:
            ema[0] = (0, 0.0, *[0.0] * 8, 0, 0, -0.0, 0.0, 0.0, 0.0, host0)
        load = [(int(c), c * 1e-3, *rng.normal(size=3).tolist(), host0 + int(c) * 1001) for c in k]
        frames = [(0x101, bytes(8), host0 + int(k[0]), True, 0), (0x7F0, b"\x01\x02", host0 + int(k[0]) + 5, False, 0)]
        other = [("controller", "pid")] if a == 0 else []
        other.append(("event", "host", "state", "", "running", host0 + int(k[0]), float(k[0]) * 1e-3))
        yield {"other": other, "ema": ema, "load": load, "frames": {"serial x": frames}}


def _write(sink_class, path, columns=False):
    sink = sink_class(path, "test")
    for batch in _batches():
        if columns:
            batch = {**batch, "ema": {f: np.array(c) for f, c in zip(EMA_FIELDS, zip(*batch["ema"]))},
                     "load": {f: np.array(c) for f, c in zip(LOAD_FIELDS, zip(*batch["load"]))}}
        sink.write_batch(batch)
        if sink.chunk_span_s >= mcapwriter.FLUSH_DEVICE_S:
            sink.flush()
    sink.finish()
    return path.read_bytes()


def test_the_log_is_the_same_file_byte_for_byte(tmp_path):
    before = _write(OneByOne, tmp_path / "before.mcap")
    assert _write(McapSink, tmp_path / "rows.mcap") == before
    assert _write(McapSink, tmp_path / "columns.mcap", columns=True) == before


def test_the_mcap_reader_reads_it_with_its_crcs(tmp_path):
    _write(McapSink, tmp_path / "x.mcap")
    with open(tmp_path / "x.mcap", "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        counts = {}
        for _, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        stats = reader.get_summary().statistics
    assert counts["/ema/telemetry"] == counts["/load_sim/telemetry"] == 700
    assert stats.message_count == sum(counts.values())


def test_chunks_close_where_add_message_closes_them(tmp_path):
    """A batch larger than what a chunk holds: the chunks end after the same messages."""
    from mcap.writer import CompressionType, Writer

    from bench.mcapbatch import BatchWriter

    cls = schemas.message_classes()["LoadTelemetry"]
    lay = pbencode.layout(cls)
    rows = [(k, k * 1e-3, 0.5 * k, -1.0, 2.0, 10**18 + k) for k in range(1000)]
    floats, ints = _split(lay, rows, LoadSample._fields)
    log = ints[:, lay.ints.index("host_time_ns")]
    publish = np.rint(floats[:, lay.floats.index("t_s")] * 1e9).astype(np.int64)
    files = []
    for batched in (False, True):
        path = tmp_path / f"{batched}.mcap"
        with open(path, "wb") as f:
            w = (BatchWriter if batched else Writer)(f, chunk_size=1500, compression=CompressionType.ZSTD,
                                                     enable_data_crcs=True)
            w.start(profile="ema-bench", library="test")
            channel = w.register_channel("/load", "protobuf", 0)
            for a in range(0, 1000, 333):
                if batched:
                    data, starts = pbencode.records(lay, floats[a:a + 333], ints[a:a + 333], channel, log[a:a + 333],
                                                    publish[a:a + 333])
                    w.add_records(channel, data, starts, log[a:a + 333])
                else:
                    for row, lt, pt in zip(rows[a:a + 333], log[a:a + 333], publish[a:a + 333]):
                        w.add_message(channel, int(lt), cls(**dict(zip(LoadSample._fields, row))).SerializeToString(),
                                      int(pt))
            w.finish()
        files.append(path.read_bytes())
    assert files[0] == files[1]
