"""The listener protocol (bench/listener.py): what a run tells its outputs, in which order, and the
protocol's defaults (a listener without the columnar form sees a replay as rows)."""

import numpy as np
import pytest

from bench import replay
from bench.config import load_config
from bench.devices import open_devices
from bench.listener import Broadcast, Event, Listener, RunEnd, RunStart, SampleWatcher
from bench.recorder import Recorder
from bench.runner import Runner
from bench.spool import SampleSpool
from drivers.telemetry import EmaSample, LoadSample
from probe import Probe
from profiles import model
from sim_backend.params import SimParams


def test_a_run_tells_a_listener_its_start_every_sample_every_event_and_its_end(tmp_path):
    config = load_config(None, env={}, overrides={"run.output_dir": str(tmp_path)})
    recorder = Recorder(tmp_path / "run.mcap")
    recorder.metadata("run", {"profile": "step", "controller": "pid", "duration_s": 0.3})  # as bench run logs it
    recorder.attachment("step.toml", "application/toml", model.resolve("step").read_bytes())
    devices = open_devices(config)
    probe = Probe()
    try:
        result = Runner(devices, config, recorder, listeners=[probe]).run(model.load("step").with_duration(0.3),
                                                                        SimParams())
    finally:
        devices.close()
        recorder.close()
    assert result.end_cause.value == "complete", result.detail
    kinds = [kind for kind, _ in probe.order]
    assert kinds.count("start") == 1 and kinds.count("end") == 1
    (start,) = probe.starts
    assert set(start.identities) == {"ema", "load_sim"} and start.identities["ema"]["device_type"] == "ema"
    assert start.controller == "pid"  # what the two terms are: the recorder names them in the log by it
    first_sample = kinds.index("ema")
    assert kinds.index("start") < first_sample
    # the host's events before START come before the first sample; the end comes after the host's "end"
    host_states = [e.state for e in probe.events if e.source == "host" and e.kind == "state"]
    assert host_states[:4] == ["connected", "configured", "armed", "running"]
    last_event = max(i for i, (kind, _) in enumerate(probe.order) if kind == "event")
    assert probe.order[last_event][1].kind == "end" and kinds.index("end") > last_event
    assert len(probe.ema) == result.samples == 300 and len(probe.load) == 300
    assert all(isinstance(s, EmaSample) for s in probe.ema) and all(isinstance(s, LoadSample) for s in probe.load)
    assert all(e.host_time_ns > 0 for e in probe.events)
    (end,) = probe.ends
    assert (end.end_cause, end.passed) == ("complete", result.passed) and end.metrics == result.metrics.as_dict()
    assert probe.closed == 0  # whoever chose a listener closes it, not the runner

    again = Probe()
    replay.feed(replay.load(str(tmp_path / "run.mcap")), again)  # the same protocol, from the log
    assert [k for k, _ in again.order][0] == "start" and [k for k, _ in again.order][-1] == "end"
    assert again.ema == [tuple(s) for s in probe.ema] and again.events == probe.events


def test_a_listener_without_the_columnar_form_gets_a_block_as_samples():
    got = []
    columns = {name: np.arange(3, dtype=np.int64 if name in ("sample_counter", "host_time_ns") else float)
               for name in EmaSample._fields}
    columns["host_time_ns"] = np.array([2**62 + 1, 2**62 + 2, 2**62 + 3], dtype=np.int64)  # beyond a float's 2**53
    SampleWatcher(got.append).on_ema_columns(columns)
    assert [s.sample_counter for s in got] == [0, 1, 2] and [s.host_time_ns for s in got] == [2**62 + 1, 2**62 + 2,
                                                                                             2**62 + 3]
    assert all(type(s.sample_counter) is int and type(s.t_s) is float for s in got)


def test_broadcast_calls_each_listener_in_order_and_closes_them_in_reverse():
    calls = []

    class Named(Listener):
        def __init__(self, name):
            self.name = name

        def on_ema(self, s):
            calls.append((self.name, "ema"))

        def on_event(self, e):
            calls.append((self.name, e.kind))

        def on_start(self, start):
            calls.append((self.name, "start"))

        def on_end(self, end):
            calls.append((self.name, "end"))

        def close(self):
            calls.append((self.name, "close"))

    both = Broadcast([Named("a"), Named("b")])
    both.on_start(RunStart({}))
    both.on_ema(EmaSample(*range(len(EmaSample._fields))))
    both.on_event(Event.now(0.0, "host", "state"))
    both.on_end(RunEnd("complete", "", {}, [], True))
    both.close()
    assert calls == [("a", "start"), ("b", "start"), ("a", "ema"), ("b", "ema"), ("a", "state"), ("b", "state"),
                     ("a", "end"), ("b", "end"), ("b", "close"), ("a", "close")]
    Listener().on_load_columns({name: np.zeros(2) for name in LoadSample._fields})  # every default does nothing


def test_the_spool_gives_back_the_samples_in_order_and_reports_a_failed_write():
    spool = SampleSpool()
    n = len(EmaSample._fields)
    for counter in (2, 0, 1):  # arrival order is not always sample order
        spool.on_ema(EmaSample(counter, counter / 1000, *([0.5] * (n - 2))))
    data = spool.columns()
    assert data["sample_counter"].tolist() == [0, 1, 2] and data["t_s"].tolist() == [0.0, 0.001, 0.002]
    spool.close()

    failures = []
    spool = SampleSpool()
    spool._file.close()
    spool._file = open("/dev/full", "wb")  # a full disk
    spool.on_failure = failures.append
    for counter in range(2000):
        spool.on_ema(EmaSample(counter, counter / 1000, *([0.5] * (n - 2))))
    assert failures and "No space left on device (ENOSPC)" in failures[0] and len(failures) == 1
    with pytest.raises(Exception, match="sample spool"):
        spool.columns()
    spool.close()
