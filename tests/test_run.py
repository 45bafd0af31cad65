"""``bench run`` on the simulation backend: every built-in profile, every way out, the log, bad input."""

import _thread
import json
import os
import signal
import time

import pytest
from click.testing import CliRunner

from bench import mcaplog
from bench.cli import cli
from bench.config import load_config
from bench.runner import EndCause, Runner, RunState
from drivers.catalogue import Fault, State
from profiles import model
from run_helpers import kill_group, runner_run, spawn_run, wait_for_file

from log_checks import assert_run_equals_sim, motion_sent, sent_anything

ENV = {"RERUN_ANALYTICS": "0"}


def bench(*args, env=None):
    return CliRunner().invoke(cli, list(args), env={**ENV, **(env or {})}, catch_exceptions=False)


def _run_json(tmp_path, *args, env=None):
    res = bench("run", *args, "--json", "--output-dir", str(tmp_path), env=env)
    assert res.exit_code in (0, 1, 3), res.output
    return json.loads(res.stdout), res.exit_code


@pytest.mark.parametrize("name", model.builtin_names())
def test_every_builtin_profile_runs_through_the_wire(tmp_path, name):
    extra = ["--force-envelope"] if name == "sinusoid" else []  # the paper's sinusoid is beyond the drive
    out, code = _run_json(tmp_path, name, "--duration", "1.0", *extra)
    assert out["end_cause"] == "complete", out["detail"]
    assert out["samples"] == 1000 and out["dropped_samples"] == 0
    assert code == (0 if out["passed"] else 1)
    log = mcaplog.read(out["mcap"])
    assert log.complete and log.end_cause == "complete"
    assert log.counts["/ema/telemetry"] == 1000 and log.counts["/load_sim/telemetry"] == 1000
    assert set(log.attachments) >= {"bench.toml", "ema_bench.dbc", f"{name}.toml"}
    assert {"run", "ema_identity", "load_sim_identity", "parameters", "result"} <= set(log.metadata)
    assert len(log.messages["/metrics"]) == 1


def test_run_metrics_equal_sim_metrics(tmp_path):
    out, _ = _run_json(tmp_path, "step", "--controller", "pid")
    assert_run_equals_sim(out, mcaplog.read(out["mcap"]), model.load("step"), "pid")


def test_json_has_the_log_and_the_end_cause(tmp_path):
    out, code = _run_json(tmp_path, "step", "--duration", "0.5")
    assert out["mcap"].endswith(".mcap") and os.path.isfile(out["mcap"])
    assert out["end_cause"] == "complete" and set(out) >= {"profile", "controller", "metrics", "limits", "passed"}


# --- every way out of a run ends safe, with a readable log that names the cause

def test_soft_limit_aborts_safe(tmp_path):
    result, runner, states, log = runner_run(tmp_path, overrides={"limits.current_a": 5.0}, during=None)
    assert result.end_cause == EndCause.SOFT_LIMIT and "i_q" in result.detail
    assert runner.state == RunState.SAFE and states == (State.SAFE, State.SAFE)
    assert log.complete and log.end_cause == "soft_limit"


def test_telemetry_timeout_aborts_safe(tmp_path):
    def cut(devices):
        devices.virtual.ema.inject["mute"] = True

    result, runner, states, log = runner_run(tmp_path, during=cut)
    assert result.end_cause == EndCause.TELEMETRY_TIMEOUT
    assert states == (State.SAFE, State.SAFE) and log.end_cause == "telemetry_timeout"


def test_dropped_samples_abort(tmp_path):
    def lossy(devices):
        devices.virtual.ema.inject["drop_every"] = 7

    result, runner, states, log = runner_run(tmp_path, during=lossy, overrides={"run.dropped_sample_budget": 5})
    assert result.end_cause == EndCause.DROPPED_SAMPLES
    assert states == (State.SAFE, State.SAFE) and log.end_cause == "dropped_samples"


def test_device_fault_aborts_and_is_recorded(tmp_path):
    def fault(devices):
        devices.virtual.ema.trip(Fault.OVERCURRENT)

    result, runner, states, log = runner_run(tmp_path, during=fault)
    assert result.end_cause == EndCause.DEVICE_FAULT and "overcurrent" in result.detail
    assert runner.state == RunState.FAULTED and states[0] == State.FAULT and states[1] == State.SAFE
    assert log.end_cause == "device_fault"
    assert any(e.kind == "fault" and e.source == "ema" for e in log.events())


def test_ctrl_c_aborts_safe(tmp_path):
    result, runner, states, log = runner_run(tmp_path, during=lambda d: _thread.interrupt_main())
    assert result.end_cause == EndCause.OPERATOR
    assert states == (State.SAFE, State.SAFE) and log.end_cause == "operator"


def test_an_exception_in_the_host_aborts_safe(tmp_path, monkeypatch):
    def broken_monitor(self, expected):
        time.sleep(0.1)
        raise RuntimeError("a bug in the host")

    monkeypatch.setattr(Runner, "_monitor", broken_monitor)
    result, runner, states, log = runner_run(tmp_path)
    assert result.end_cause == EndCause.HOST_ERROR and "a bug in the host" in result.detail
    assert states == (State.SAFE, State.SAFE) and log.end_cause == "host_error"
    assert any(e.kind == "exception" and "RuntimeError" in e.detail for e in log.events())


def test_sigterm_aborts_safe_and_closes_the_log(tmp_path):
    proc = spawn_run(tmp_path, "--duration", "20")
    path = wait_for_file(tmp_path, proc=proc)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 3, err
    assert json.loads(out)["end_cause"] == "terminated"
    log = mcaplog.read(path)
    assert log.complete and log.end_cause == "terminated"


def test_a_killed_bench_and_writer_lose_at_most_a_second(tmp_path):
    proc = spawn_run(tmp_path, "--duration", "20")
    path = wait_for_file(tmp_path, proc=proc)
    time.sleep(1.5)
    kill_group(proc)
    # what the device had sent by the kill: its sample counter in the last telemetry we logged, plus < 1 s
    log = mcaplog.read(path)
    assert not log.complete
    samples = log.counts["/ema/telemetry"]
    assert samples > 1000
    res = bench("inspect", str(path), "--json")
    assert res.exit_code == 0 and json.loads(res.stdout)["telemetry_samples"] == samples
    res = bench("recover", str(path), "-o", str(tmp_path / "fixed.mcap"))
    assert res.exit_code == 0, res.output
    fixed = mcaplog.read(tmp_path / "fixed.mcap")
    # the log's samples, then those its journal holds beyond them (bench/journal.py): each once, in order
    counters = [m.sample_counter for _, m in fixed.messages["/ema/telemetry"]]
    assert fixed.complete and counters == list(range(len(counters))) and len(counters) >= samples
    # the standard reader (summary and index) reads the recovered file
    from mcap.reader import make_reader

    with open(tmp_path / "fixed.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == sum(fixed.counts.values())


def test_killed_file_message_loss_is_bounded_by_the_flush_interval(tmp_path):
    """Compare the last logged sample with the wall clock of the kill: in real time at most 0.3 s is lost."""
    proc = spawn_run(tmp_path, "--duration", "20")
    path = wait_for_file(tmp_path, proc=proc)
    time.sleep(1.0)
    killed_ns = time.time_ns()
    kill_group(proc)
    last = max(t for t, _ in mcaplog.read(path).messages["/ema/telemetry"])
    assert (killed_ns - last) / 1e9 < 0.3


def test_a_killed_bench_leaves_its_writer_to_finish_the_file(tmp_path):
    proc = spawn_run(tmp_path, "--duration", "20")
    path = wait_for_file(tmp_path, proc=proc)
    proc.kill()  # the bench alone: its log writer sees the pipe end and completes the file
    proc.wait(timeout=10)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not mcaplog.read(path).complete:
        time.sleep(0.1)
    log = mcaplog.read(path)
    assert log.complete and log.counts["/ema/telemetry"] > 0


def test_a_profile_outside_the_envelope_is_refused_before_anything_moves(tmp_path):
    res = bench("run", "sinusoid", "--output-dir", str(tmp_path))
    assert res.exit_code == 2
    line = res.output.strip().splitlines()
    assert len(line) == 1 and "voltage limit: predicted 270 V" in line[0] and "0.578 rad" in line[0]
    (path,) = tmp_path.glob("*.mcap")
    log = mcaplog.read(path, keep_raw=True)
    assert sent_anything(log), "the devices were reached (identified) before the refusal"
    assert motion_sent(log) == []
    assert log.end_cause == "refused"


@pytest.mark.parametrize("args,message", [
    (["run", "nope"], "no profile 'nope'"),
    (["run", "step", "--set", "nope=1"], "unknown parameter 'nope'"),
    (["run", "step", "--backend", "hardware", "--ema-serial", "/dev/no-such-port", "--load-serial", "/dev/no-such-2"],
     "cannot open serial port '/dev/no-such-port'"),
    (["run", "step", "--ema-interface", "slcan", "--ema-channel", "/dev/x"], "the simulation backend runs its devices on media of its own"),
    (["run", "step", "--force-envelope", "--backend", "hardware", "--ema-serial", "/dev/x"],
     "--force-envelope is for the simulation backend"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, message):
    res = bench(*args, "--output-dir", str(tmp_path))
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], res.output


def test_bad_profile_files_are_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\nduration_s = [")
    res = bench("run", str(bad), "--output-dir", str(tmp_path))
    assert res.exit_code == 2 and "not valid TOML" in res.output
    bad.write_text('name = "x"\nduration_s = 1.0\ncolour = "red"\n[reference]\nkind = "step"\namplitude_rad = 0.1\n')
    res = bench("run", str(bad), "--output-dir", str(tmp_path))
    assert res.exit_code == 2 and "unknown key 'colour'" in res.output
    res = bench("run", str(tmp_path / "missing.toml"), "--output-dir", str(tmp_path))
    assert res.exit_code == 2 and "no profile" in res.output


def test_bad_bench_toml_is_one_line_and_exit_2(tmp_path):
    cfg = tmp_path / "bench.toml"
    cfg.write_text("[limits]\ntravel = 1.0\n")
    res = bench("run", "step", "--config", str(cfg))
    assert res.exit_code == 2 and "unknown key 'limits.travel'" in res.output
    cfg.write_text("[limits]\ntravel_rad = 'far'\n")
    res = bench("config", "show", "--config", str(cfg))
    assert res.exit_code == 2 and "'limits.travel_rad' expects a number" in res.output
    res = bench("config", "show", env={"EMA_BENCH_RUN_DROPPED_SAMPLE_BUDGET": "many"})
    assert res.exit_code == 2 and "EMA_BENCH_RUN_DROPPED_SAMPLE_BUDGET" in res.output


def test_config_show_says_where_each_value_came_from(tmp_path):
    cfg = tmp_path / "bench.toml"
    cfg.write_text("[limits]\ntravel_rad = 0.9\n")
    config = load_config(cfg, env={"EMA_BENCH_RUN_OPERATOR": "ada"}, overrides={"run.output_dir": "x"})
    assert config.sources["limits.travel_rad"] == str(cfg) and config["limits.travel_rad"] == 0.9
    assert config.sources["run.operator"] == "environment EMA_BENCH_RUN_OPERATOR" and config.operator == "ada"
    assert config.sources["run.output_dir"] == "command line"
    assert config.sources["ema.channel"] == "default"
    res = bench("config", "show", "--config", str(cfg))
    assert res.exit_code == 0 and "limits.travel_rad" in res.output


def test_profiles_commands():
    res = bench("profiles", "list")
    assert res.exit_code == 0 and all(n in res.output for n in ("step", "sinusoid", "multistep", "triangle", "chirp"))
    res = bench("profiles", "show", "chirp")
    assert res.exit_code == 0 and 'kind = "chirp"' in res.output
    assert bench("profiles", "check", "step").exit_code == 0
    res = bench("profiles", "check", "sinusoid")
    assert res.exit_code == 1 and "REFUSED: voltage limit" in res.output


def test_devices_lists_and_pings():
    res = bench("devices")
    assert res.exit_code == 0, res.output
    assert "virtual" in res.output and "EMA on serial pty" in res.output and "firmware 1.0.0" in res.output
    assert "load simulator on CAN virtual:ema-bench" in res.output
    assert "udp_multicast" not in res.output
