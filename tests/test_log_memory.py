"""`bench inspect`, `report`, `compare` and `export --format csv` read a log in memory that does not
grow with its length.

A count, not a time: the peak resident memory (the kernel's ru_maxrss of a child process) of each
command on a run's log made 6 and 24 times as long, turned into bytes per telemetry sample. Inspect
streams (a bit a sample); report and compare summarise the run in two streaming passes
(bench/runsummary.py), csv export joins the two telemetry streams as they pass (bench/csvexport.py).
Holding the telemetry as columns, as they did before, cost 184 bytes a sample (262 measured for
report), a decoded message a sample about 2.5 KB.
"""

import json
import os
import subprocess
import sys

import pytest

WHOLE_FIELDS = ("voltage_saturated", "current_saturated")  # floats as columns, uint32 on the wire
ENV = {**os.environ, "RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg"}


# The child reports its own high-water mark as it exits: the parent's rusage of a child counts the
# memory of the process it was forked from (the test runner) too.
MEASURED = """
import atexit, os, runpy, sys
def report():
    with open(os.environ["BENCH_HWM_FILE"], "w") as f:
        f.write(next(line for line in open("/proc/self/status") if line.startswith("VmHWM:")))
atexit.register(report)
sys.argv = ["bench", *sys.argv[1:]]
runpy.run_module("bench", run_name="__main__")
"""


def _measured(tmp_path, *args) -> tuple[subprocess.CompletedProcess, int]:
    """``bench ARGS`` as a child process: (its result, its peak resident memory in bytes)."""
    hwm = tmp_path / "hwm"
    res = subprocess.run([sys.executable, "-c", MEASURED, *args], env={**ENV, "BENCH_HWM_FILE": str(hwm)},
                         capture_output=True, text=True, timeout=600)
    kb = hwm.read_text().split()[1]
    return res, int(kb) * 1024


def lengthened(src: str, dst, times: int) -> int:
    """``src``'s log written again with its telemetry repeated ``times`` times, one after the other
    (sample counters, device and host times shifted on), its metadata, attachments and events kept;
    returns the EMA samples written. A long log made in seconds, with the real run's content."""
    from bench import mcaplog, schemas
    from bench.mcapwriter import EMA_FIELDS, LOAD_FIELDS, McapSink

    log = mcaplog.read(src, topics=None)
    ema, load = schemas.sample_names(log.telemetry("/ema/telemetry")), log.telemetry("/load_sim/telemetry")
    n, span_s = ema["sample_counter"].size, float(ema["t_s"][-1] + ema["t_s"][1] - ema["t_s"][0])
    host_span = int(ema["host_time_ns"][-1] - ema["host_time_ns"][0]) + 1_000_000
    sink = McapSink(dst, "test")
    run = dict(log.metadata["run"], duration_s=str(span_s * times))
    other = [("controller", run["controller"])]  # the EMA's message type, as the recorder tells the writer
    other += [("metadata", name, run if name == "run" else data) for name, data in log.metadata.items()]
    other += [("attachment", a.name, a.media_type, a.data, a.log_time) for a in log.attachments.values()]
    sink.write_batch({"other": other, "ema": [], "load": [], "frames": {}})
    for k in range(times):
        batch = {"other": [], "frames": {}}
        for name, columns, fields in (("ema", ema, EMA_FIELDS), ("load", load, LOAD_FIELDS)):
            shifted = dict(columns, sample_counter=columns["sample_counter"] + k * n, t_s=columns["t_s"] + k * span_s,
                           host_time_ns=columns["host_time_ns"] + k * host_span)
            typed = [shifted[f].astype(int) if f in WHOLE_FIELDS else shifted[f] for f in fields]
            batch[name] = list(zip(*[c.tolist() for c in typed]))
        sink.write_batch(batch)
    last_ns = int(ema["host_time_ns"][-1]) + (times - 1) * host_span
    events = [("event", e.source, e.kind, e.detail, e.state, last_ns, span_s * times) for e in log.events()]
    sink.write_batch({"other": events, "ema": [], "load": [], "frames": {}})
    sink.finish()
    return n * times


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """A 10 s run's log made 60 s and 240 s long: {times: (path, EMA samples)}. Both hold several of
    the writer's 4 MB chunks, so that what a chunk costs to read is in both, and more samples than the
    streams hold back to reorder (bench/ordered.py), so that both have filled what is bounded."""
    folder = tmp_path_factory.mktemp("runs")
    res = subprocess.run([sys.executable, "-m", "bench", "run", "step", "--fast", "--duration", "10",
                          "--output-dir", str(folder), "--json"], env=ENV, capture_output=True, text=True, timeout=600)
    assert res.returncode in (0, 1, 3), res.stderr
    out = {}
    for times in (6, 24):
        path = folder / f"x{times}.mcap"
        out[times] = (str(path), lengthened(json.loads(res.stdout)["mcap"], path, times))
    assert out[6][1] > 20_000, out  # a run cut short on a loaded machine still has to be a run
    return out


def _bytes_per_sample(logs, tmp_path, *command) -> float:
    peaks, samples = [], []
    for seconds, (mcap, n) in sorted(logs.items()):
        args = [a.replace("{log}", mcap).replace("{out}", str(tmp_path / f"out{seconds:g}")) for a in command]
        res, peak = _measured(tmp_path, *args)
        assert res.returncode in (0, 1), (args, res.stderr[-500:])
        peaks.append(peak)
        samples.append(n)
    slope = (peaks[1] - peaks[0]) / (samples[1] - samples[0])
    print(f"{command[0]}: {peaks} bytes at {samples} samples: {slope:.1f} bytes a sample")
    return slope


def test_inspect_streams_in_memory_that_does_not_grow_with_the_log(logs, tmp_path):
    # the file's pages are let go as they are read (the memory map alone was 117 bytes a sample)
    assert _bytes_per_sample(logs, tmp_path, "inspect", "{log}", "--json") < 30


STREAMED = 30  # bytes a sample: what the page cache's and the allocator's noise leaves of a slope of zero


def test_report_streams_in_memory_that_does_not_grow_with_the_log(logs, tmp_path):
    assert _bytes_per_sample(logs, tmp_path, "report", "{log}", "--out", "{out}", "--json") < STREAMED


def test_compare_streams_in_memory_that_does_not_grow_with_the_logs(logs, tmp_path):
    assert _bytes_per_sample(logs, tmp_path, "compare", "{log}", "{log}", "--out", "{out}", "--json") < STREAMED


def test_csv_export_streams_in_memory_that_does_not_grow_with_the_log(logs, tmp_path):
    assert _bytes_per_sample(logs, tmp_path, "export", "{log}", "--format", "csv", "-o", "{out}.csv") < STREAMED


def test_columns_are_the_messages_fields_in_sample_order_across_blocks():
    import numpy as np

    from bench.columns import TelemetryColumns
    from bench.schemas import message_classes

    cls = message_classes()["LoadTelemetry"]
    rng = np.random.default_rng(1)
    n = 3 * TelemetryColumns.BLOCK + 17  # several blocks and growths, and a part block
    counters = np.arange(n)
    counters[100:110] = counters[100:110][::-1]  # out of order, as a reordered batch would be
    counters[500] = counters[499]  # a duplicate keeps its logged order
    host = 1_797_331_076_695_717_131 + np.arange(n)  # beyond 2**53: must stay exact
    torque = rng.normal(size=n)
    gather = TelemetryColumns()
    for i in range(n):
        gather(0, cls(sample_counter=int(counters[i]), t_s=counters[i] * 1e-3, torque_meas_nm=torque[i],
                      host_time_ns=int(host[i])))
    got = gather.columns()
    order = np.argsort(counters, kind="stable")
    assert list(got) == [f.name for f in cls.DESCRIPTOR.fields]
    assert got["sample_counter"].dtype == np.int64 and got["t_s"].dtype == float
    np.testing.assert_array_equal(got["sample_counter"], counters[order])
    np.testing.assert_array_equal(got["host_time_ns"], host[order])
    np.testing.assert_array_equal(got["torque_meas_nm"], torque[order])
    np.testing.assert_array_equal(got["torque_cmd_nm"], np.zeros(n))
    assert TelemetryColumns().columns() == {}


def test_a_long_series_is_drawn_from_its_envelope_with_every_extreme():
    import numpy as np

    from bench.figures import MAX_LINE_POINTS, envelope

    t = np.arange(600_001) * 1e-3
    y = np.sin(t) + np.random.default_rng(2).normal(scale=0.01, size=t.size)
    y[123_457] = 9.0  # a one-sample spike survives
    y[400_001] = -9.0
    x, v = envelope(t, y)
    assert v.size <= MAX_LINE_POINTS and np.all(np.diff(x) >= 0)
    assert v.max() == 9.0 and v.min() == -9.0
    per = -(-y.size // (MAX_LINE_POINTS // 2))  # each bucket's lowest and highest sample are kept
    for start in range(0, y.size, 37 * per):
        bucket = y[start:start + per]
        assert bucket.max() in v and bucket.min() in v
    short = t[:MAX_LINE_POINTS], y[:MAX_LINE_POINTS]
    assert envelope(*short)[1] is short[1]  # drawn whole: the figures of a short run are its data
