"""The DSP's scope: a capture at the current-loop rate, configured before ARM, uploaded after the run
(ISO-TP on CAN and, in envelope frames, on serial), recorded in the MCAP file, used for the hf metrics."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from bench import mcaplog
from bench import scope as bench_scope
from bench.cli import cli
from bench.config import load_config
from bench.devices import open_devices
from bench.metrics import hf_rms
from bench.recorder import Recorder
from bench.runner import Runner
from bench.scope_data import METADATA, TOPIC, from_log
from bench.simrun import run_profile
from bench.upload import upload
from drivers import scope
from drivers.catalogue import State
from drivers.device import start_all
from drivers.ema import EmaClient
from drivers.errors import DeviceError, ProtocolError
from drivers.link import Link
from drivers.loadsim import LoadSimClient
from drivers.pty import open_pty
from drivers.resources import TransportSpec, open_transport
from profiles import model
from sim_backend.capture import Capture
from sim_backend.engine import COL, N_LOG
from sim_backend.params import SimParams

from hw_helpers import NullModem, stderr_line
from wire_helpers import make_wire

RATE_HZ = 10000.0


def scoped_run(tmp_path, table, *, prof=None, duration_s=0.4, config=None, before=None, params=None):
    """A run through the Runner as fast as possible, with ``table`` as the profile's [scope]; ``before(devices)``
    runs once the devices are open. Returns the result and the log."""
    # a machine loaded by other jobs must not end these runs by a telemetry timeout (that monitor has tests of its own)
    config = load_config(None, env={}, overrides={"backend.realtime": False, "run.output_dir": str(tmp_path),
                                                  "run.telemetry_timeout_s": 1.0,
                                                  "backend.devices": "thread", **(config or {})})  # before() reaches into them
    prof = (prof or model.load("step")).with_duration(duration_s).with_scope(table)
    recorder = Recorder(tmp_path / "run.mcap")
    devices = open_devices(config)
    try:
        if before is not None:
            before(devices)
        result = Runner(devices, config, recorder).run(prof, params or SimParams())
    finally:
        devices.close()
        recorder.close()
    return result, mcaplog.read(tmp_path / "run.mcap")


def capture_of(log):
    return from_log(log.metadata.get(METADATA, {}), log.telemetry(TOPIC))


def sim_10khz(prof, duration_s):
    return run_profile(prof.with_duration(duration_s), SimParams(), None, RATE_HZ).result.data


def assert_within_quantisation(capture, expected, periods):
    """Each captured channel equals the simulation's values at ``periods`` to half its LSB (plus the
    float32 rounding of the scale the device reports)."""
    for name, lsb in zip(capture.channels, capture.scales):
        want = expected[name][periods]
        err = np.abs(capture.values(name) - want)
        assert err.max() <= lsb / 2 + 1e-6 * lsb + np.abs(want).max() * 1e-7, (name, err.max(), lsb)


CHANNELS = ["i_q_a", "u_q_v", "theta_s_rad", "ctrl_a"]


@pytest.mark.parametrize("transport", ["serial", "can"])
def test_the_capture_equals_bench_sim_at_10_khz(tmp_path, transport):
    """Uploaded over the serial envelope and over CAN (ISO-TP) alike, the 10 kHz capture is bench sim's
    `--sample-rate-hz 10000` run to the capture's quantisation; hf_current_rms_a comes from it."""
    config = {} if transport == "serial" else {"ema.transport": "can"}
    result, log = scoped_run(tmp_path, {"channels": CHANNELS, "length_samples": 4000}, config=config)
    assert result.end_cause.value == "complete" and result.passed, result.detail
    capture = capture_of(log)
    assert capture.channels == tuple(CHANNELS) and capture.samples == 4000 and capture.sample_rate_hz == RATE_HZ
    # the log names the PID's term as frame D does; the capture reads it back as the channel ctrl_a
    logged = log.telemetry(TOPIC)
    assert "omega_ref_rad_s" in logged and "ctrl_a" not in logged and not np.isnan(logged["omega_ref_rad_s"]).any()
    assert capture.trigger == "start" and capture.trigger_index == 0 and capture.t0_s == 0.0
    assert result.scope["samples"] == 4000 and result.scope["error"] is None
    expected = sim_10khz(model.load("step"), 0.4)
    assert_within_quantisation(capture, expected, np.arange(4000))
    # the capture's time base is the device's: sample k at k / 10 kHz, as bench sim's
    assert np.allclose(capture.t_s, expected["t_s"][:4000], atol=1e-12)
    # int16 rounding moves each sample by at most LSB/2, so the RMS of its part above 500 Hz by at most that
    # (triangle inequality, and a high-pass passes no more than the whole): the stated tolerance is 0.5 mA
    assert result.metrics.hf_current_rms_a == pytest.approx(hf_rms(expected["i_q_a"][:4000], RATE_HZ), abs=0.5e-3)


def test_hf_current_rms_over_a_whole_run_equals_the_direct_simulation(tmp_path):
    """One channel, the whole 1.6 s run: the bench's hf_current_rms_a is bench sim's at 10 kHz within 0.5 mA."""
    result, _ = scoped_run(tmp_path, {"channels": ["i_q_a"]}, duration_s=1.6)
    direct = run_profile(model.load("step").with_duration(1.6), SimParams(), None, RATE_HZ).metrics
    assert result.scope["samples"] == 16000
    assert result.metrics.hf_current_rms_a == pytest.approx(direct.hf_current_rms_a, abs=0.5e-3)
    assert direct.hf_current_rms_a > 0.05  # a band with something in it: the comparison means something


def late_step():
    """The step of the built-in profile, 0.2 s after START: the capture has quiet samples before it."""
    table = {"name": "late_step", "duration_s": 1.0, "controller": "pid",
             "reference": {"kind": "step", "amplitude_rad": 1.0, "start_s": 0.2}}
    return model.from_dict(table, "<test>")


def test_a_fault_capture_holds_the_pre_trigger_samples(tmp_path):
    """Overcurrent trip at 5 A: the capture holds the 1000 samples before the trip sample and the trip sample
    (the power stage is off after it), each as bench sim computed it."""
    prof = late_step()

    def low_trip(devices):
        devices.virtual.ema.params["overcurrent_trip_a"] = 5.0

    table = {"channels": ["i_q_a", "theta_s_rad"], "length_samples": 2000, "pretrigger_samples": 1000,
             "trigger": "fault"}
    result, log = scoped_run(tmp_path, table, prof=prof, duration_s=1.0, before=low_trip)
    assert result.end_cause.value == "device_fault" and "overcurrent" in result.detail
    capture = capture_of(log)
    assert capture.trigger == "fault" and capture.trigger_index == 1000 and capture.samples == 1001
    trip_period = int(round(capture.trigger_t_s * RATE_HZ))
    assert trip_period % 10 == 0 and trip_period > 2000  # a telemetry sample, after the step at 0.2 s
    expected = sim_10khz(prof, 1.0)
    periods = np.arange(trip_period - 1000, trip_period + 1)
    assert_within_quantisation(capture, expected, periods)
    i_q = expected["i_q_a"]
    assert abs(i_q[trip_period]) > 5.0 >= abs(i_q[trip_period - 10])  # the trip: the first telemetry sample above


def test_a_lost_frame_is_asked_for_again(tmp_path):
    """A consecutive frame of block 2 lost on the line: ISO-TP's sequence number shows it, the block is asked
    for again, and the capture is whole; the log says a block was retried."""
    def lose(devices):
        devices.virtual.ema.scope.lose_frame(5, transfers=1)

    result, log = scoped_run(tmp_path, {"channels": CHANNELS, "length_samples": 2000}, before=lose)
    blocks = scope.block_count(2000, len(CHANNELS))
    # (a loaded machine may add a retry of its own: at least the one)
    assert result.passed and result.scope["attempts"] >= blocks + 1
    retries = [e.detail for e in log.events() if e.kind == "scope_retry"]
    assert retries and "block 1 of 4, attempt 1" in retries[0] and "WrongSequenceNumber" in retries[0]
    assert_within_quantisation(capture_of(log), sim_10khz(model.load("step"), 0.4), np.arange(2000))


def test_an_upload_that_keeps_losing_frames_is_reported_not_short(tmp_path):
    def lose(devices):
        devices.virtual.ema.scope.lose_frame(40, transfers=10)

    result, log = scoped_run(tmp_path, {"channels": CHANNELS, "length_samples": 2000}, before=lose)
    assert result.end_cause.value == "complete" and not result.passed
    assert "block 1 of 4 not received whole in 3 attempts" in result.scope["error"]
    assert "scope_failed" in [e.kind for e in log.events()]
    assert not log.telemetry(TOPIC) and METADATA not in log.metadata  # nothing short in the log


def test_a_trigger_that_never_fires_is_reported(tmp_path):
    table = {"channels": ["i_q_a"], "trigger": "rising", "trigger_channel": "i_q_a", "trigger_level": 30.0}
    result, _ = scoped_run(tmp_path, table, duration_s=0.2)
    assert not result.passed and "trigger never fired" in result.scope["error"]


def test_a_threshold_trigger_with_pre_trigger_and_decimation(tmp_path):
    """i_q rising through 6 A, every 2nd period (5 kHz), 100 samples before it."""
    table = {"channels": ["i_q_a"], "length_samples": 300, "pretrigger_samples": 100, "decimation": 2,
             "trigger": "rising", "trigger_level": 6.0}
    result, log = scoped_run(tmp_path, table, prof=late_step(), duration_s=0.4)
    capture = capture_of(log)
    assert capture.sample_rate_hz == RATE_HZ / 2 and capture.samples == 300 and capture.trigger_index == 100
    first = int(round(capture.t0_s * RATE_HZ))
    periods = first + 2 * np.arange(300)
    expected = sim_10khz(late_step(), 0.4)
    assert_within_quantisation(capture, expected, periods)
    i_q = expected["i_q_a"][periods]
    assert i_q[99] < 6.0 <= i_q[100]


# --- the capture buffer alone


def log_of(n_periods, values):
    log = np.zeros((N_LOG, n_periods))
    log[COL["t_s"]] = np.arange(n_periods) / RATE_HZ
    log[COL["i_q_a"]] = values
    return log


def configured(**fields):
    c = Capture()
    f = scope.field_enum()
    for name, value in fields.items():
        assert c.acceptable(f[name.upper()], value), name
        c.set(f[name.upper()], value)
    return c


def test_the_pre_trigger_ring_wraps_and_keeps_the_latest_samples():
    codes = scope.channel_codes()
    c = configured(length_samples=50, pretrigger_samples=10, trigger_kind=scope.trigger_codes()["rising"],
                   trigger_level=0.5, channel_0=codes["i_q_a"])
    c.arm("pid", RATE_HZ)
    values = np.arange(1000.0) * 1e-3  # i_q = k mA at period k (k LSB): through 0.5 A at k = 500
    for k0 in range(0, 1000, 37):  # chunks that do not line up with anything
        c.feed(log_of(1000, values)[:, k0:k0 + 37], k0)
    assert c.state == "complete" and c.trigger_index == 10 and c.first_period == 490
    assert (c.samples()[:, 0] == np.arange(490, 540)).all()


def test_the_configuration_is_checked_against_the_buffer():
    f, codes = scope.field_enum(), scope.channel_codes()
    c = configured(length_samples=4096)
    for slot in (f.CHANNEL_0, f.CHANNEL_1, f.CHANNEL_2, f.CHANNEL_3):
        assert c.acceptable(slot, codes["u_q_v"])
        c.set(slot, codes["u_q_v"])
    assert not c.acceptable(f.LENGTH_SAMPLES, 4097)  # 4 x 4097 words do not fit
    assert not c.acceptable(f.PRETRIGGER_SAMPLES, 4096)  # at least the trigger sample after it
    assert not c.acceptable(f.DECIMATION, 0.5) and not c.acceptable(f.TRIGGER_KIND, 9)
    assert not c.acceptable(f.CHANNEL_0, 42) and not c.acceptable(f.TRIGGER_LEVEL, float("nan"))


def test_every_channel_of_the_catalogue_has_a_unit_and_a_simulated_value():
    # (the log's schema takes its channels from the catalogue itself: bench/schemas.py scope_channels)
    assert set(scope.UNITS) == set(scope.channel_codes())
    assert all(name in COL for name in scope.channel_codes())


def test_the_buffer_fits_the_f28335():
    # 4 channels x 4096 int16 samples = 16 384 16-bit words: four of the eight 4K-word L0-L7 SARAM blocks
    assert scope.CAPACITY_WORDS == 4 * 4096 == 16_384
    assert scope.HEADER_BYTES + scope.BLOCK_DATA_BYTES <= 4095  # one classic ISO-TP message per block


# --- bad input: one line, exit 2, nothing moved


@pytest.mark.parametrize("spec,says", [
    ("channels=i_q_a+u_q_v+u_d_v+i_d_a,length_samples=4097", "fit 4096 samples"),
    ("channels=i_x", "expected a channel among"),
    ("channels=i_q_a,length_samples=100,pretrigger_samples=100", "pretrigger_samples"),
    ("channels=i_q_a,trigger=rising", "needs trigger_level"),
    ("channels=i_q_a,trigger=sometimes", "trigger: expected one of"),
    ("channels=i_q_a,trigger=time,trigger_time_s=2.5", "trigger_time_s: expected a time from 0 to the run's 2 s"),
    ("channels=i_q_a,lenght_samples=10", "--scope expects KEY=VALUE"),
    ("channels=i_q_a,length_samples=1e3", "whole number"),
])
def test_a_bad_scope_is_refused_before_anything_moves(tmp_path, spec, says):
    out = CliRunner().invoke(cli, ["run", "step", "--output-dir", str(tmp_path), "--scope", spec])
    assert out.exit_code == 2, out.output
    assert says in out.output and len(out.output.strip().splitlines()) == 1
    assert not list(tmp_path.glob("*.mcap"))


def test_the_controllers_terms_are_taken_by_the_names_the_log_gives_them(tmp_path):
    """--scope takes s1_rad for the CNFTSMC as it takes ctrl_a (the DBC's scope table); another controller's
    term names are refused with the run's own."""
    from bench.scope import spec_of

    cnftsmc = model.load("step").with_scope({"channels": ["s1_rad", "i_q_a"], "trigger": "rising",
                                             "trigger_channel": "s2_rad", "trigger_level": 0.1}, "<test>")
    spec = spec_of(cnftsmc, "cnftsmc")
    assert spec.channels == ("ctrl_a", "i_q_a") and spec.trigger_channel == "ctrl_b"
    assert spec.describe().startswith("s1_rad+i_q_a") and "s2_rad rising" in spec.describe()
    assert spec_of(model.load("step").with_scope({"channels": ["ctrl_a"]}, "<test>"), "pid").channels == ("ctrl_a",)
    with pytest.raises(Exception, match="omega_ref_rad_s, speed_int_a .controller pid., but got 's1_rad'"):
        spec_of(cnftsmc, "pid")
    out = CliRunner().invoke(cli, ["run", "step", "--controller", "pid", "--output-dir", str(tmp_path),
                                   "--scope", "channels=s1_rad"])
    assert out.exit_code == 2 and "but got 's1_rad'" in out.output and not list(tmp_path.glob("*.mcap"))


def test_a_scope_table_round_trips_through_a_profile_file(tmp_path):
    table = {"channels": ["i_q_a", "u_q_v"], "length_samples": 1024, "trigger": "time", "trigger_time_s": 0.5}
    prof = model.load("step").with_scope(table, "<test>")
    path = tmp_path / "p.toml"
    path.write_text(model.to_toml(prof))
    assert model.load(str(path)).scope == table
    path.write_text(model.to_toml(prof).replace("length_samples = 1024", "length_samples = true"))
    with pytest.raises(Exception, match="length_samples"):
        model.load(str(path))


# --- the report


def test_the_report_takes_the_hf_metric_and_a_figure_from_the_capture(tmp_path):
    ran = CliRunner().invoke(cli, ["run", "step", "--fast", "--duration", "0.3", "--output-dir", str(tmp_path), "--json",
                                   "--scope", "channels=i_q_a+u_q_v,length_samples=3000"],
                             env={"EMA_BENCH_RUN_TELEMETRY_TIMEOUT_S": "1.0"})
    assert ran.exit_code in (0, 1), ran.output  # 0.3 s of a step: its steady-state limits may fail
    run = json.loads(ran.output)
    assert run["scope"]["samples"] == 3000 and run["metrics"]["hf_current_rms_a"] > 0
    out = CliRunner().invoke(cli, ["report", run["mcap"], "--out", str(tmp_path / "rep"), "--json"])
    assert out.exit_code == ran.exit_code, out.output
    report = json.loads(out.output)
    assert report["metrics"]["hf_current_rms_a"] == pytest.approx(run["metrics"]["hf_current_rms_a"], rel=1e-12)
    assert report["scope"]["samples"] == 3000 and set(report["scope"]["hf_rms"]) == {"i_q_a", "u_q_v"}
    assert any(f.endswith("_scope.png") for f in report["figures"])
    assert "Scope (the DSP's capture at 10000 Hz)" in Path(report["html"]).read_text()


def test_a_run_without_a_scope_reports_hf_as_before(tmp_path):
    """No [scope]: the host clears the device's scope, nothing is captured, hf_current_rms_a stays n/a at 1 kHz."""
    def leftover(devices):  # a capture configured by an earlier run must not come back
        codes, f = scope.channel_codes(), scope.field_enum()
        devices.virtual.ema.scope.capture.set(f.CHANNEL_0, codes["i_q_a"])

    result, log = scoped_run(tmp_path, None, duration_s=0.2, before=leftover)
    assert result.scope == {} and result.metrics.hf_current_rms_a is None
    assert not log.telemetry(TOPIC)


# --- the virtual EMA in another process, behind python-can's slcan driver (tests/test_cross_process.py's setup)


def test_a_capture_from_another_process_over_slcan():

    device_end, host_end = open_pty(), open_pty()
    modem = NullModem(device_end, host_end)
    proc = subprocess.Popen([sys.executable, "-m", "bench", "sim-device", "--ema-interface", "slcan", "--ema-channel",
                             device_end.slave_path, "--fast"], stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, RERUN_ANALYTICS="0"))
    prof = model.load("step").with_duration(0.3).with_scope({"channels": ["i_q_a", "u_d_v"], "length_samples": 1500})
    try:
        assert stderr_line(proc).startswith("sim-device: EMA on CAN slcan:")
        link = Link(open_transport(TransportSpec(interface="slcan", channel=host_end.slave_path)))
        ema, load = EmaClient(link, timeout_s=2.0), LoadSimClient(link, timeout_s=2.0)
        session = bench_scope.Session(link, bench_scope.spec_of(prof), timeout_s=2.0)
        try:
            ema.connect()
            load.connect()
            upload(ema, load, prof, SimParams())
            session.configure()
            ema.arm(5)
            load.arm(5)
            start_all([ema, load], 5)
            ema.wait_for_state({State.SAFE}, timeout_s=60)
            outcome = session.collect()
        finally:
            session.close()
            ema.close()
            load.close()
            link.close()
    finally:
        proc.terminate()
        proc.communicate(timeout=10)
        modem.close()
    assert outcome.error is None and outcome.capture.samples == 1500
    assert_within_quantisation(outcome.capture, sim_10khz(model.load("step"), 0.3), np.arange(1500))


# --- the protocol's states, through a client on the wire (tests/wire_helpers.py)


def _wire_run(kind, spec_table, *, realtime=False, during=None, duration_s=0.3):
    """Configure, arm, start; ``during(w, samples)`` while it runs; returns the wire (closed) and a scope
    client's results gathered by ``during`` and after the run."""

    prof = model.load("sinusoid").with_duration(duration_s).with_scope(spec_table)
    w = make_wire(kind, realtime=realtime)
    session = bench_scope.Session(w.ema.link, bench_scope.spec_of(prof), timeout_s=1.0)
    seen = {}
    try:
        w.ema.connect()
        w.load.connect()
        upload(w.ema, w.load, prof, SimParams())
        session.configure()
        samples = []
        w.ema.add_sample_listener(samples.append)
        w.ema.arm(9)
        w.load.arm(9)
        start_all([w.ema, w.load], 9)
        if during is not None:
            during(w, samples, session, seen)
        w.ema.wait_for_state({State.SAFE, State.FAULT}, timeout_s=30)
        seen["outcome"] = session.collect()
        seen["bench"] = w.bench
    finally:
        session.close()
        w.close()
    return seen


def test_the_scope_refuses_changes_and_uploads_while_it_records():
    def while_running(w, samples, session, seen):
        f = scope.field_enum()
        with pytest.raises(DeviceError, match="wrong_state"):
            session.client.configure([(f.LENGTH_SAMPLES, 100.0)])
        with pytest.raises(DeviceError, match="refused the upload of block 0: wrong_state"):
            session.client.upload_block(0, 1.0)
        seen["status"] = session.client.status()

    seen = _wire_run("can", {"channels": ["i_q_a"], "length_samples": 1000}, realtime=True, during=while_running)
    assert seen["status"].state in ("triggered", "complete")  # running: the capture fills (or is full)
    assert seen["outcome"].error is None and seen["outcome"].capture.samples == 1000


@pytest.mark.parametrize("kind", ["serial", "can"])
def test_a_watchdog_trip_triggers_a_fault_capture_with_its_ramp(kind):
    """The host goes quiet: the capture's trigger is the watchdog's trip sample, the 20 ms ramp after it."""
    def go_quiet(w, samples, session, seen):
        while len(samples) < 300:
            time.sleep(0.01)
        for client in (w.ema, w.load):
            client.stop_heartbeat()
        w.ema.wait_for_state({State.FAULT}, timeout_s=3.0)
        for client in (w.ema, w.load):
            client._start_heartbeat()

    table = {"channels": ["i_q_ref_a"], "length_samples": 1500, "pretrigger_samples": 1000, "trigger": "fault"}
    seen = _wire_run(kind, table, realtime=True, during=go_quiet, duration_s=10.0)
    capture = seen["outcome"].capture
    assert capture.trigger == "fault" and capture.trigger_index == 1000
    if seen["bench"].ema.watchdog_trip is None:  # a loaded machine held the run loop back: the housekeeping
        assert capture.samples == 1000  # backstop tripped first, with no ramp (docs/protocol.md, "Watchdog")
        return
    trip_sample, _ = seen["bench"].ema.watchdog_trip
    assert capture.samples == 1000 + 200  # the ramp: 20 ms at 10 kHz, then the power stage is off
    assert capture.trigger_t_s == pytest.approx(trip_sample / 1000.0, abs=1e-9)
    limits = SimParams().i_max_a * (20 - 1 - np.arange(200) // 10) / 20  # the limit on i_q*, per telemetry step
    ramp = np.abs(capture.values("i_q_ref_a")[1000:])
    assert (ramp[10:] <= limits[:-10] + 1e-3).all()  # i_q* applies the limit one position-loop step late


def test_profiles_check_checks_the_scope_table(tmp_path):
    path = tmp_path / "p.toml"
    good = model.load("step").with_scope({"channels": ["i_q_a", "u_q_v"], "trigger": "fault",
                                          "pretrigger_samples": 4000}, "<test>")
    path.write_text(model.to_toml(good))
    out = CliRunner().invoke(cli, ["profiles", "check", str(path)])
    assert out.exit_code == 0 and "scope: i_q_a+u_q_v, 8192 samples (4000 before the trigger)" in out.output
    path.write_text(model.to_toml(good).replace('"u_q_v"', '"u_x"'))
    out = CliRunner().invoke(cli, ["profiles", "check", str(path)])
    assert out.exit_code == 2 and "expected a channel among" in out.output


def test_the_mf4_export_carries_the_capture_as_a_channel_group(tmp_path):
    pytest.importorskip("asammdf")
    from bench import mdf4

    _, log = scoped_run(tmp_path, {"channels": ["i_q_a", "u_q_v"], "length_samples": 2000}, duration_s=0.3)
    # the Runner alone attaches no profile; the export needs only the log's topics and metadata
    exported = mdf4.export(tmp_path / "run.mcap", tmp_path / "run.mf4")
    assert exported.samples[mdf4.SCOPE_GROUP] == 2000
    from asammdf import MDF

    capture = capture_of(log)
    with MDF(tmp_path / "run.mf4") as mdf:
        for name in capture.channels:
            sig = mdf.get(f"scope.{name}")
            assert sig.unit == scope.UNITS[name]
            assert np.array_equal(sig.samples, capture.values(name))
            assert np.allclose(sig.timestamps, capture.t_s, atol=1e-9)


def test_a_lost_flow_control_frame_is_asked_for_again():
    """The host's first flow-control frame lost: the device waits for it (N_Bs), the host for the
    consecutive frames (N_Cr); both give up, the host asks again, the block arrives."""
    def lose_first_flow_control(w, samples, session, seen):
        session.client.transfer.drop = lambda n: n == 0

    seen = _wire_run("serial", {"channels": ["i_q_a"], "length_samples": 1000}, during=lose_first_flow_control)
    outcome = seen["outcome"]
    assert outcome.error is None and outcome.capture.samples == 1000
    assert outcome.attempts >= scope.block_count(1000, 1) + 1  # at least the one retry


def test_a_damaged_block_is_refused():
    data = np.arange(20, dtype="<i2").tobytes()
    header = scope.BlockHeader(2, 0, 1, 10, 0, 10, 0, 0, 1, 0, RATE_HZ, (0, 3, 255, 255), (1e-3, 1e-2, 0.0, 0.0),
                               scope.crc32(data))
    block = scope.pack_block(header, data)
    got, got_data = scope.unpack_block(block)
    assert got_data == data and (got.channels, got.samples, got.crc32) == (header.channels, 10, header.crc32)
    assert got.scales == tuple(float(np.float32(s)) for s in header.scales)  # float32 on the wire
    flipped = bytearray(block)
    flipped[-1] ^= 0x01
    with pytest.raises(ProtocolError, match="CRC-32"):
        scope.unpack_block(bytes(flipped))
    with pytest.raises(ProtocolError, match="expected 40 data bytes"):
        scope.unpack_block(block[:-2])


def test_a_fault_between_decimated_samples_keeps_the_time_base():
    """decimation 3: a fault at period 1000 (not on the grid) fires at period 1002, the next sample; every
    sample keeps its period (first_period + 3 i)."""
    codes = scope.channel_codes()
    c = configured(length_samples=100, pretrigger_samples=50, decimation=3,
                   trigger_kind=scope.trigger_codes()["fault"], channel_0=codes["i_q_a"])
    c.arm("pid", RATE_HZ)
    values = np.arange(2000.0) * 1e-3  # k LSB at period k
    c.feed(log_of(2000, values)[:, :1000], 0)
    c.trigger_now(1000)
    c.feed(log_of(2000, values)[:, 1000:1001], 1000)  # the fault's own period: not a sample
    c.finish()
    held = c.samples()[:, 0]
    assert c.state == "complete" and c.trigger_index == 50 and len(held) == 50
    assert c.first_period == 1002 - 50 * 3 and (held == c.first_period + 3 * np.arange(50)).all()
