"""Opt-in tests on the real bench (``pytest --hardware``): identify, parameter readback, a small step, the safe abort.

They read the bench's own bench.toml (``--bench-config FILE`` or ``EMA_BENCH_CONFIG=FILE``), and keep to
what a first power-up allows: a 0.02 rad step with loose pass/fail limits and tight soft limits, and a
gentle 0.02 rad sine aborted in the middle. Without a bench they skip with one line.

``EMA_BENCH_REHEARSE=slcan`` or ``=serial`` points them at ``bench sim-device`` (real time) behind
pseudo-terminal null modems instead: what a real bench looks like to the host, for checking these tests
without one (docs/VALIDATION.md, "The hardware path").
"""

from __future__ import annotations

import _thread
import json
import os
import struct
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from bench import mcaplog
from bench.config import load_config
from bench.devices import open_devices
from bench.listener import SampleWatcher
from bench.recorder import Recorder
from bench.runner import EndCause, Runner, RunState
from drivers import catalogue
from drivers.catalogue import DeviceType, State
from drivers.device import f32
from profiles import model
from sim_backend.params import SimParams

from hw_helpers import WIRINGS, open_bench

pytestmark = pytest.mark.hardware

HERE = Path(__file__).parent / "hardware"
# soft limits for a first power-up, beside profiles of 0.02 rad and < 3 A (bench sim's figures): a
# bench.toml that is tighter still keeps its own
FIRST_POWER_UP = {"limits.travel_rad": 0.1, "limits.current_a": 6.0, "limits.load_torque_nm": 20.0}
ABORT_AFTER_SAMPLES = 500  # 0.5 s into the slow sine
SAFE_WITHIN_S = 0.5  # from the host entering STOPPING (ABORT sent) to each device reporting SAFE


@pytest.fixture(scope="session")
def bench_config(request, tmp_path_factory):
    """The bench's bench.toml, or a rehearsal bench's; skip (one line) if neither is given."""
    rehearse = os.environ.get("EMA_BENCH_REHEARSE")
    if rehearse:
        if rehearse not in WIRINGS:
            pytest.fail(f"EMA_BENCH_REHEARSE expects one of {', '.join(WIRINGS)}, but got '{rehearse}'")
        bench = open_bench(rehearse)  # real time, as a real bench runs
        try:
            with bench.host_attached():  # this session's processes take turns at the host ends
                yield bench.write_toml(tmp_path_factory.mktemp("rehearsal") / "bench.toml")
        finally:
            bench.close()
        return
    path = request.config.getoption("--bench-config") or os.environ.get("EMA_BENCH_CONFIG")
    if not path:
        pytest.skip("no bench configured: give --bench-config FILE or EMA_BENCH_CONFIG=FILE (the bench's bench.toml)")
    path = Path(path)
    if not path.is_file():
        pytest.fail(f"no such bench.toml: {path}")
    if load_config(path).simulation:
        pytest.skip(f"{path} configures the simulation backend: set backend.kind = \"hardware\" for the real bench")
    yield path


def _first_power_up(path: Path):
    config = load_config(path)
    tight = {k: min(v, config[k]) for k, v in FIRST_POWER_UP.items()}
    return load_config(path, overrides=tight)


@pytest.fixture
def devices(bench_config):
    devices = open_devices(load_config(bench_config), timeout_s=2.0)
    yield devices
    devices.close()


def test_identify(devices):
    ema, load = devices.ema.connect(), devices.load.connect()
    ours = catalogue.protocol_version()
    for client, ident, kind in ((devices.ema, ema, DeviceType.EMA), (devices.load, load, DeviceType.LOAD_SIM)):
        assert ident.device_type == kind
        assert ident.protocol[0] == ours[0] and ident.protocol[1] >= ours[1], (ident.protocol, ours)
        assert client.status.state != State.FAULT, (
            f"{client.LABEL} reports a latched fault ({client.status.fault.name.lower()}): clear it before testing")
    assert devices.ema.telemetry_hz > 0 and devices.load.telemetry_hz > 0


def test_every_dsp_parameter_reads_back_equal_in_float32(devices):
    devices.ema.connect()
    wanted = SimParams().dsp_values()  # what bench run uploads without --set or --params
    devices.ema.write_parameters(wanted, verify=False)
    back = devices.ema.read_parameters()
    assert set(wanted) <= set(back), sorted(set(wanted) - set(back))
    differ = {n: (f32(v), back[n]) for n, v in wanted.items()
              if struct.pack("<f", v) != struct.pack("<f", back[n])}
    assert differ == {}, f"read back differently (wanted, got): {differ}"
    devices.load.connect()
    assert set(devices.load.read_parameters()) == set(devices.load.parameter_index)


def test_a_small_step(bench_config):
    config = _first_power_up(bench_config)
    # the bench's own EMA_BENCH_* settings stay in force (as in this process's load_config); the tight limits win
    tight = {"EMA_BENCH_" + k.replace(".", "_").upper(): str(config[k]) for k in FIRST_POWER_UP}
    env = {**os.environ, "RERUN_ANALYTICS": "0", **tight}
    proc = subprocess.run([sys.executable, "-m", "bench", "run", str(HERE / "first_step.toml"), "--config",
                           str(bench_config), "--json"], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode in (0, 1, 3), proc.stderr
    out = json.loads(proc.stdout)
    assert out["end_cause"] == "complete", out["detail"]
    assert out["dropped_samples"] == 0 and proc.returncode == 0, (out["limits"], proc.stderr)
    log = mcaplog.read(out["mcap"])
    assert log.complete and log.end_cause == "complete" and log.metadata["run"]["backend"] == "hardware"
    assert log.metadata["config"]["limits.current_a"].startswith(f"{config['limits.current_a']} ")


def test_the_safe_abort(bench_config, tmp_path):
    config = _first_power_up(bench_config)
    devices = open_devices(config, timeout_s=2.0)
    recorder = Recorder(tmp_path / "abort.mcap")
    fired = threading.Event()

    def abort_midway(sample):
        if sample.sample_counter >= ABORT_AFTER_SAMPLES and not fired.is_set():
            fired.set()
            _thread.interrupt_main()  # as Ctrl-C: the runner's own way out

    runner = Runner(devices, config, recorder, listeners=[SampleWatcher(abort_midway)])
    try:
        result = runner.run(model.load(str(HERE / "slow_sine.toml")), SimParams())
        states = {"ema": devices.ema.status, "load_sim": devices.load.status}
    finally:
        devices.close()
        recorder.close()
    assert fired.is_set() and result.end_cause == EndCause.OPERATOR, (result.end_cause, result.detail)
    assert runner.state == RunState.SAFE
    assert {k: s.state for k, s in states.items()} == {"ema": State.SAFE, "load_sim": State.SAFE}, states
    log = mcaplog.read(tmp_path / "abort.mcap")
    assert log.complete and log.end_cause == "operator"
    events = log.messages["/events"]
    (stopping,) = [t for t, e in events if e.source == "host" and e.kind == "state" and e.state == "stopping"]
    for device in ("ema", "load_sim"):
        safe = [t for t, e in events if e.source == device and e.kind == "state" and "-> safe" in e.detail]
        assert safe, f"{device} never reported SAFE"
        print(f"{device}: SAFE {(safe[0] - stopping) / 1e9 * 1e3:.1f} ms after STOPPING")
        assert (safe[0] - stopping) / 1e9 <= SAFE_WITHIN_S, f"{device} took {(safe[0] - stopping) / 1e9:.3f} s"
