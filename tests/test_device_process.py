"""The simulation backend's devices in a process of their own (bench/device_process.py): started and
stopped by the run, told the simulated hardware exactly, and never outliving the bench."""

import os
import signal
import time

import pytest

from bench import mcaplog
from bench.device_process import DeviceProcess, is_devices_process, rig_assignments
from bench.errors import BenchError
from drivers.pty import open_pty
from run_helpers import host_states, spawn_run, wait_for_file
from sim_backend.params import SimParams, parse_assignments


def children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` and that run bench sim-device (from /proc: no extra package)."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmdline = f.read()
        except OSError:  # ended meanwhile
            continue
        if ppid == pid and (b"sim-device" in cmdline or is_devices_process(int(entry))):
            out.append(int(entry))
    return out


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_the_rig_reaches_the_device_process_exactly():
    rig = SimParams().with_overrides({"j_flap_kgm2": 0.1 / 3, "alpha_rad": 1e-3 * 2 ** 0.5,
                                      "smc_derivatives": "difference"})
    args = rig_assignments(rig)
    assert args[0::2] == ["--set"] * 3
    assert SimParams().with_overrides(parse_assignments(args[1::2])) == rig
    assert rig_assignments(SimParams()) == []


def test_a_run_records_where_its_devices_ran_and_reaps_them(tmp_path):
    """The bench closes its links and reaps the devices' process while it closes and indexes the log
    (Devices.close(wait=False), Devices.reap): when it returns the process is gone, not a zombie nor an orphan
    reparented to init, and no reader of a line saw it hang up (a traceback on stderr)."""
    proc = spawn_run(tmp_path, "--duration", "0.5", "--fast")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert err == ""
    (path,) = tmp_path.glob("*.mcap")
    log = mcaplog.read(path)
    where = log.metadata["devices"]["devices"]
    assert where.startswith("virtual, in process ")
    assert log.metadata["devices"]["ema"].startswith("serial /dev/pts/")
    assert not os.path.exists(f"/proc/{int(where.split()[3])}")


@pytest.mark.parametrize("target", ["bench", "group"])
def test_kill_9_of_the_bench_leaves_no_device_process(tmp_path, target):
    proc = spawn_run(tmp_path, "--duration", "30")
    wait_for_file(tmp_path, proc=proc)
    (device,) = children(proc.pid)
    (os.kill if target == "bench" else os.killpg)(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    deadline = time.monotonic() + 10  # its watchdog stops the devices (0.25 s), then the process ends
    while alive(device) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not alive(device), "the device process outlived the bench"


def test_a_run_ends_its_device_process(tmp_path):
    proc = spawn_run(tmp_path, "--duration", "30")
    path = wait_for_file(tmp_path, proc=proc)
    (device,) = children(proc.pid)
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the bench's group; the device process is not in it
    proc.communicate(timeout=30)
    assert proc.returncode == 3
    assert host_states(mcaplog.read(path))[-2:] == ["stopping", "safe"]  # stopped over the wire, then ended
    assert not alive(device)


def test_a_device_process_that_cannot_start_is_one_error(tmp_path):
    pty = open_pty()
    try:
        process = DeviceProcess({"ema": pty}, fault_plan=str(tmp_path / "no-such-plan.toml"))
    finally:
        pty.close()
    with pytest.raises(BenchError, match="ended before it was ready"):
        process.wait_ready(timeout_s=60)
    assert process.proc.returncode == 2  # the child's own one line went to stderr


def test_a_device_process_started_for_another_run_is_refused_and_ended(tmp_path):
    from bench.config import load_config
    from bench.device_process import start
    from bench.devices import open_devices

    fast = load_config(None, env={}, overrides={"run.output_dir": str(tmp_path)})
    process = start(fast, SimParams())
    assert process is not None and list(process.host_ends) == ["ema", "load_sim"]
    paced = load_config(None, env={}, overrides={"run.output_dir": str(tmp_path), "backend.realtime": True})
    with pytest.raises(BenchError, match="started for another run"):
        open_devices(paced, rig=SimParams(), process=process)
    assert process.proc.poll() is not None  # ended, not left behind
    assert start(load_config(None, env={}, overrides={"backend.devices": "thread"})) is None


def test_an_unknown_place_for_the_devices_is_bad_input(tmp_path):
    from click.testing import CliRunner

    from bench.cli import cli

    res = CliRunner().invoke(cli, ["run", "step", "--output-dir", str(tmp_path)],
                             env={"EMA_BENCH_BACKEND_DEVICES": "elsewhere", "RERUN_ANALYTICS": "0"})
    assert res.exit_code == 2 and res.output.count("\n") == 1
    assert "'backend.devices' expects one of process, thread, but got 'elsewhere'" in res.output
    assert not list(tmp_path.iterdir())  # nothing started, nothing written


@pytest.mark.parametrize("realtime", [True, False], ids=["realtime", "fast"])
def test_the_device_process_is_real_time_only_when_paced_to_the_clock(realtime):
    """Paced to the clock the devices take the bench's SCHED_RR (other work must not starve them); as fast as
    possible they are busy all the time and run at normal priority, even under a real-time parent."""
    from bench import priority

    with priority.realtime() as scheduling:
        process = DeviceProcess(["ema", "load_sim"], realtime=realtime)
    try:
        process.wait_ready(timeout_s=120)
        policy = os.sched_getscheduler(process.pid)
    finally:
        process.close()
    if not scheduling.startswith("SCHED_RR"):
        pytest.skip(f"real-time scheduling is not allowed here: {scheduling}")
    assert policy == (os.SCHED_RR if realtime else os.SCHED_OTHER)


def test_told_to_stop_the_device_process_ends_by_itself_and_close_reaps_it(tmp_path):
    """bench run tells its devices' process to stop when the run ends and reaps it after the report
    (Devices.close(wait=False)): stopped, it ends without anyone waiting; close then collects its CPU time."""
    from bench.config import load_config
    from bench.device_process import start

    process = start(load_config(None, env={}, overrides={"run.output_dir": str(tmp_path)}), SimParams())
    try:
        process.wait_ready()
        process.stop()
        process.stop()  # twice is harmless
        deadline = time.monotonic() + 30
        while process.proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert process.proc.returncode == 0
    finally:
        process.close()
    assert process.cpu_s is not None and process.cpu_s > 0


@pytest.mark.parametrize("how", ["fork", "spawn", "spawn because a thread runs"])
def test_the_devices_process_is_forked_when_it_can_be_and_says_the_same_either_way(tmp_path, monkeypatch, capfd, how):
    """Forked from a bench with no other thread (bench/device_process.py); a new interpreter otherwise. Either way
    a child that cannot start says why in one line on the bench's stderr, and exits 2."""
    import subprocess
    import threading

    if how == "spawn":
        monkeypatch.setenv("EMA_BENCH_DEVICE_START", "spawn")
    release = threading.Event()
    other = threading.Thread(target=release.wait, daemon=True) if how.endswith("runs") else None
    if other is not None:
        other.start()
    try:
        pty = open_pty()
        try:
            process = DeviceProcess({"ema": pty}, fault_plan=str(tmp_path / "no-such-plan.toml"))
        finally:
            pty.close()
    finally:
        release.set()
    assert isinstance(process.proc, subprocess.Popen) == (how != "fork")
    with pytest.raises(BenchError, match="ended before it was ready"):
        process.wait_ready(timeout_s=60)
    assert process.proc.returncode == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no-such-plan.toml" in err[0], err


def test_a_forked_devices_process_is_named_and_in_a_session_of_its_own():
    pty = open_pty()
    try:
        process = DeviceProcess({"ema": pty})
    finally:
        pty.close()
    try:
        process.wait_ready(timeout_s=60)
        assert is_devices_process(process.pid)
        with open(f"/proc/{process.pid}/comm") as f:
            assert f.read().strip() == "sim-device"
        assert os.getsid(process.pid) == process.pid != os.getsid(0)
    finally:
        process.close()
    assert process.proc.returncode == 0 and process.cpu_s is not None
