"""A logging failure is a fault: a write that fails (no space, the writer gone) aborts the run at once,
the devices safe, cause ``log_failed`` with the OS's reason; what was written stays readable; a run
that cannot record does not move."""

import multiprocessing
import os
import signal
import subprocess

import pytest
from click.testing import CliRunner

from bench import mcaplog, mcaprecover
from bench.cli import cli
from bench.config import load_config
from bench.devices import open_devices
from bench.errors import BenchError
from bench.recorder import Recorder
from bench.runner import EndCause, LogUnwritable, Runner, RunState
from drivers.catalogue import State
from profiles import model
from run_helpers import runner_run
from sim_backend.params import SimParams

QUOTA = 600_000  # the log's disk holds the set-up and about a second of a real-time run
# These tests are about the log, not the telemetry monitor: a loaded machine must not end them first.
PATIENT = {"run.telemetry_timeout_s": 1.0}


def test_a_full_disk_aborts_the_run_at_once(tmp_path):
    result, runner, states, log = runner_run(tmp_path, duration_s=20.0, quota_bytes=QUOTA, overrides=PATIENT)
    assert result.end_cause == EndCause.LOG_FAILED
    assert "No space left on device (ENOSPC)" in result.detail and "\n" not in result.detail
    assert runner.state == RunState.SAFE and states == (State.SAFE, State.SAFE)
    assert result.samples < 10_000  # stopped long before the profile's end (20 000 samples)
    # what reached the disk is read up to the cut, and recovered
    assert not log.complete and log.counts["/ema/telemetry"] > 0
    assert os.path.getsize(tmp_path / "run.mcap") <= QUOTA
    # the journal beside it (on another disk than the full one here) holds what the log could not take
    assert mcaprecover.recover(tmp_path / "run.mcap", tmp_path / "fixed.mcap").journal_records > 0
    fixed = mcaplog.read(tmp_path / "fixed.mcap", topics={"/ema/telemetry"})
    counters = [m.sample_counter for _, m in fixed.messages["/ema/telemetry"]]
    assert fixed.complete and counters == list(range(len(counters))) and len(counters) > log.counts["/ema/telemetry"]


def test_a_dead_writer_aborts_the_run(tmp_path):
    def kill_writer(devices):
        (writer,) = [p for p in multiprocessing.active_children() if p.name == "ema-bench recorder"]
        os.kill(writer.pid, signal.SIGKILL)

    result, runner, states, log = runner_run(tmp_path, duration_s=20.0, during=kill_writer, after=1000, overrides=PATIENT)
    assert result.end_cause == EndCause.LOG_FAILED and "killed by signal 9" in result.detail
    assert states == (State.SAFE, State.SAFE) and result.samples < 10_000
    assert log.counts["/ema/telemetry"] > 0  # the chunks flushed before the kill


def test_a_log_that_cannot_be_written_refuses_the_run_before_anything_moves(tmp_path):
    with pytest.raises(BenchError, match=r"No space left on device \(ENOSPC\)"):
        Recorder(tmp_path / "run.mcap", quota_bytes=20)  # not even the header fits: refused at once
    assert list(tmp_path.iterdir()) == [], "no log left that holds nothing (a file is whole or absent)"
    # the header fits, the first chunk does not: refused at the check before arming, nothing moved
    config = load_config(None, env={}, overrides={"run.output_dir": str(tmp_path), "backend.devices": "thread"})
    recorder = Recorder(tmp_path / "run.mcap", quota_bytes=2_000)
    devices = open_devices(config)
    runner = Runner(devices, config, recorder)
    try:
        with pytest.raises(LogUnwritable, match=r"No space left on device \(ENOSPC\); nothing moved"):
            runner.run(model.load("step"), SimParams())
        assert devices.virtual.ema.samples_sent == 0 and devices.virtual.ema.state == State.IDLE
        assert devices.virtual.ema.run_token is None and devices.virtual.load_sim.run_token is None  # never armed
    finally:
        devices.close()
        recorder.close()
    assert recorder.error == "No space left on device (ENOSPC)"


def _mount_tmpfs(where, size="2m") -> bool:
    if os.geteuid() != 0:
        return False
    where.mkdir()
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                          capture_output=True).returncode == 0


@pytest.mark.parametrize("speed", ["--fast", "--realtime"])
def test_a_real_full_disk_is_exit_3_with_the_os_reason(tmp_path, speed):
    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk):
        pytest.skip("needs root and mount to make a small tmpfs")
    try:
        res = CliRunner().invoke(cli, ["run", "step", "--duration", "60", speed, "--output-dir", str(disk)],
                                 env={"RERUN_ANALYTICS": "0", "EMA_BENCH_RUN_TELEMETRY_TIMEOUT_S": "1.0"})
        assert res.exit_code == 3, res.output
        line = res.stderr.strip()
        assert "\n" not in line and line.startswith("aborted: log_failed: ") and "No space left on device" in line
        (path,) = disk.glob("*.mcap")
        log = mcaplog.read(path)
        assert log.counts["/ema/telemetry"] > 0 and log.metadata["run"]["profile"] == "step"
    finally:
        subprocess.run(["umount", str(disk)], check=True)
