"""Test helpers: ``bench run`` as a real subprocess in a process group of its own, as a terminal runs it,
and what its log says about how the run ended."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

from bench import mcaplog
from bench.config import load_config
from bench.devices import open_devices
from bench.listener import SampleWatcher
from bench.recorder import Recorder
from bench.runner import Runner
from drivers.link import default_codec
from profiles import model
from sim_backend.params import SimParams

# These runs test signals and logs; a machine loaded by other jobs must not end them first by a
# telemetry timeout (that monitor has tests of its own).
ENV = {"RERUN_ANALYTICS": "0", "EMA_BENCH_RUN_TELEMETRY_TIMEOUT_S": "1.0"}


def spawn_run(tmp_path, *args, profile="step", env=None):
    """``python -m bench run`` with this interpreter (and PYTHONPATH: the code under test); ``env`` over ENV."""
    return subprocess.Popen(
        [sys.executable, "-m", "bench", "run", profile, "--realtime", "--output-dir", str(tmp_path), "--json", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, **ENV, **(env or {})},
        start_new_session=True,  # its own process group: the bench and its log writer, as in a terminal
    )


def wait_for_file(tmp_path, timeout_s=60.0, min_bytes=200_000, proc=None):
    """The run's log once it holds ``min_bytes`` (well into the run); fails at once if ``proc`` ended."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the run ended early, exit {proc.returncode}: {proc.stderr.read()}")
        files = list(tmp_path.glob("*.mcap"))
        if files and files[0].stat().st_size > min_bytes:
            return files[0]
        time.sleep(0.05)
    raise AssertionError("the run did not get going")


def kill_group(proc, signum=signal.SIGKILL):
    os.killpg(proc.pid, signum)
    proc.wait(timeout=10)


def samples_after_abort(log: mcaplog.RunLog) -> int:
    """EMA samples the device made after the host's first ABORT, by the device's clock (a real-time run):
    the abort's host time is put on the device's timeline by the earliest sample's arrival, so samples
    still in flight when the abort was sent do not count. At 1 kHz: milliseconds of device time."""
    abort_id = default_codec()["ABORT"].frame_id
    sent = [t for _, is_rx, fid, _, t in log.frames() if fid == abort_id and not is_rx]
    assert sent, "no ABORT frame was recorded"
    ema = log.telemetry()
    offset_ns = (ema["host_time_ns"] - (ema["t_s"] * 1e9).astype("int64")).min()  # the fastest arrival
    abort_device_s = (sent[0] - offset_ns) / 1e9
    return int((ema["t_s"] > abort_device_s).sum())


def host_states(log: mcaplog.RunLog) -> list[str]:
    return [e.state for e in log.events() if e.source == "host" and e.kind == "state"]


def runner_run(tmp_path, profile="step", duration_s=3.0, realtime=True, overrides=None, during=None, after=50,
               quota_bytes=None, faults=None):
    """A run through :class:`Runner` in this process, the virtual devices on threads of it so that ``during(devices)``
    can reach into them (on a thread of its own once ``after`` samples have arrived). Returns the result, the
    runner, the devices' final states, the log."""
    config = load_config(None, env={}, overrides={"backend.realtime": realtime, "run.output_dir": str(tmp_path),
                                                  "backend.devices": "thread", **(overrides or {})})
    recorder = Recorder(tmp_path / "run.mcap", quota_bytes=quota_bytes)
    devices = open_devices(config, faults=faults)
    fired = threading.Event()

    def watch(sample):
        if sample.sample_counter >= after and not fired.is_set() and during is not None:
            fired.set()
            threading.Thread(target=during, args=(devices,), daemon=True).start()

    runner = Runner(devices, config, recorder, listeners=[SampleWatcher(watch)])
    try:
        result = runner.run(model.load(profile).with_duration(duration_s), SimParams())
        states = (devices.ema.status.state, devices.load.status.state)
        if faults is not None:  # what the devices themselves say, whether or not the host can hear them
            time.sleep(0.5)
            states = (devices.virtual.ema.state, devices.virtual.load_sim.state)
    finally:
        devices.close()
        recorder.close()
    log = mcaplog.read(tmp_path / "run.mcap")
    return result, runner, states, log


def process_tree(pid: int) -> list[int]:
    """``pid`` and every process under it, whatever session it is in (the devices' process has its own)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    tree, todo = [], [pid]
    while todo:
        p = todo.pop()
        tree.append(p)
        todo += children.get(p, [])
    return tree


def freeze(pids, seconds: float) -> None:
    """Stop ``pids`` for ``seconds`` and let them go on, as this machine's freezes do (drivers/stalls.py)."""
    for p in pids:
        os.kill(p, signal.SIGSTOP)
    time.sleep(seconds)
    for p in pids:
        os.kill(p, signal.SIGCONT)
