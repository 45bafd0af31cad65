"""Ctrl-C, SIGTERM and SIGHUP, to the bench or to its whole process group, end a run as a monitor abort
does: ABORT sent, devices safe, stop/safe/end events written, the log complete, exit 3, one line."""

import json
import os
import signal

import pytest

from bench import mcaplog
from run_helpers import host_states, samples_after_abort, spawn_run, wait_for_file

CAUSE = {signal.SIGINT: "operator", signal.SIGTERM: "terminated", signal.SIGHUP: "terminated"}


@pytest.mark.parametrize("signum, to_group", [
    (signal.SIGINT, True), (signal.SIGTERM, True), (signal.SIGHUP, True), (signal.SIGINT, False),
], ids=["ctrl-c-group", "sigterm-group", "sighup-group", "sigint-bench-alone"])
def test_a_stop_signal_ends_the_run_as_an_abort(tmp_path, signum, to_group):
    proc = spawn_run(tmp_path, "--duration", "20")
    path = wait_for_file(tmp_path, proc=proc)
    (os.killpg if to_group else os.kill)(proc.pid, signum)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 3, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith("aborted: ") and signal.Signals(signum).name in err
    assert json.loads(out)["end_cause"] == CAUSE[signum]
    log = mcaplog.read(path)
    assert log.complete and log.end_cause == CAUSE[signum]
    assert host_states(log)[-2:] == ["stopping", "safe"]
    assert samples_after_abort(log) <= 100  # the device safe within 100 ms of device time
    assert log.metadata["result"]["end_cause"] == CAUSE[signum]


def test_a_second_ctrl_c_does_not_cut_the_finishing_short(tmp_path):
    proc = spawn_run(tmp_path, "--duration", "20")
    path = wait_for_file(tmp_path, proc=proc)
    for _ in range(5):
        os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 3, err
    log = mcaplog.read(path)
    assert log.complete and log.end_cause == "operator"


def test_a_signal_before_the_devices_start_is_an_abort_with_nothing_moved(tmp_path, monkeypatch):
    from click.testing import CliRunner

    import bench.devices
    from bench.cli import cli

    def open_devices(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)  # handled in the main thread, here
        raise AssertionError("the signal was not raised")

    monkeypatch.setattr(bench.devices, "open_devices", open_devices)
    res = CliRunner().invoke(cli, ["run", "step", "--output-dir", str(tmp_path)], env={"RERUN_ANALYTICS": "0"})
    assert res.exit_code == 3, res.output
    assert res.stderr.strip() == "aborted: terminated (SIGTERM) before the devices were started; nothing moved"
    (path,) = tmp_path.glob("*.mcap")
    log = mcaplog.read(path)
    assert log.complete and log.end_cause == "terminated" and not list(log.frames())
