"""The bench's timeouts and the virtual devices' watchdogs count the time their own process ran (drivers/stalls.py):
a freeze of the whole machine (host and devices at once, as this virtual machine does) is not a fault, and a
peer that goes quiet while the observer runs is still caught on time."""

import json
import os
import re

import pytest

from bench import mcaplog
from bench.device_process import is_devices_process
from drivers.stalls import RunningClock
from run_helpers import freeze, process_tree, spawn_run, wait_for_file

DEFAULT_TIMEOUT = {"EMA_BENCH_RUN_TELEMETRY_TIMEOUT_S": "0.1"}  # the bench's own default, not run_helpers' 1.0 s


class FakeTime:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_a_late_wake_beyond_the_tolerance_is_a_stall_and_the_clock_does_not_count_it():
    t = FakeTime()
    clock = RunningClock(tolerance_s=0.02, monotonic=t)
    start = clock.now()
    deadline = clock.deadline(0.01)
    t.t += 0.025  # 15 ms late: within the tolerance, scheduling jitter
    assert clock.woke(deadline) == 0.0 and clock.now() - start == pytest.approx(0.025)
    deadline = clock.deadline(0.01)
    t.t += 0.21  # 200 ms late: the process did not run from its deadline on
    assert clock.woke(deadline) == pytest.approx(0.2)
    assert clock.now() - start == pytest.approx(0.035) and clock.count == 1


def test_one_freeze_seen_by_several_threads_counts_once():
    t = FakeTime()
    clock = RunningClock(tolerance_s=0.02, monotonic=t)
    deadlines = [clock.deadline(0.001), clock.deadline(0.01), clock.deadline(0.05)]  # three threads' sleeps
    t.t += 0.3
    lost = [clock.woke(d) for d in deadlines]
    assert clock.lost_s == pytest.approx(0.299) and sum(lost) == pytest.approx(0.299)
    assert clock.count == 1 and clock.longest_s == pytest.approx(0.299)
    t.t += 1.0  # a second freeze, later: its own span
    deadline = clock.deadline(0.01)
    t.t += 0.1
    clock.woke(deadline)
    assert clock.count == 2 and clock.lost_s == pytest.approx(0.389)


def test_a_thread_past_its_deadline_is_overdue_until_it_wakes_and_reports_its_stall():
    """One processor stopping alone holds the wake-ups of some threads while others run: the running ones
    must not judge a timeout until the overdue ones have woken and reported."""
    import threading

    t = FakeTime()
    clock = RunningClock(tolerance_s=0.02, monotonic=t)
    deadline = clock.deadline(0.05)  # this thread "sleeps" 50 ms
    t.t += 0.06
    assert clock.overdue_s() == 0.0  # 10 ms late: within the tolerance
    t.t += 0.1
    assert clock.overdue_s() == pytest.approx(0.11)
    other = threading.Thread(target=lambda: clock.deadline(10.0))  # another thread, asleep well within its time
    other.start()
    other.join()
    assert clock.overdue_s() == pytest.approx(0.11)  # the latest sleeper decides
    assert clock.woke(deadline) == pytest.approx(0.11) and clock.overdue_s() == 0.0


def test_a_thread_gone_for_good_is_not_overdue_for_ever():
    t = FakeTime()
    clock = RunningClock(tolerance_s=0.02, monotonic=t)
    clock.deadline(0.01)  # a thread that ended, or blocked, without waking from this sleep
    t.t += 1.0
    assert clock.overdue_s() == pytest.approx(0.99)
    t.t += 10.0
    assert clock.overdue_s() == 0.0  # no freeze lasts that long: every timeout would wait for it otherwise


def test_waiting_for_overdue_threads_is_bounded():
    clock = RunningClock(tolerance_s=0.0)
    clock.deadline(-1.0)  # a thread that never woke again (blocked for good): the wait gives up
    import threading
    waited = []
    thread = threading.Thread(target=lambda: waited.append(clock.wait_until_running(0.05)))
    thread.start()
    thread.join()
    assert 0.05 <= waited[0] < 1.0


def _freeze_a_run(tmp_path, which: str, seconds: float):
    proc = spawn_run(tmp_path, "--duration", "4", env=DEFAULT_TIMEOUT)
    path = wait_for_file(tmp_path, proc=proc, min_bytes=150_000)
    tree = process_tree(proc.pid)
    devices = [p for p in tree[1:] if is_devices_process(p)]
    assert devices, "the devices run in a process of their own (the default)"
    frozen = {"all": tree, "devices": devices, "bench": [p for p in tree if p not in devices]}[which]
    device_policy = os.sched_getscheduler(devices[0])
    freeze(frozen, seconds)
    out, err = proc.communicate(timeout=60)
    log = mcaplog.read(path)
    # in real time the devices' process is scheduled as the bench is (SCHED_RR where allowed): load cannot starve it
    assert (device_policy == os.SCHED_RR) == log.metadata["host"]["scheduling"].startswith("SCHED_RR")
    return proc.returncode, json.loads(out), err, log


def test_a_freeze_of_the_whole_machine_is_not_a_fault(tmp_path):
    """Before drivers/stalls.py: `telemetry_timeout: no telemetry for 0.401 s (limit 0.1 s)`, exit 3."""
    code, result, err, log = _freeze_a_run(tmp_path, "all", 0.4)
    assert code == 0, err
    assert result["end_cause"] == "complete" and result["samples"] == 4000 and result["dropped_samples"] == 0
    assert log.complete and log.end_cause == "complete"
    stalls = [e for e in log.events() if e.kind == "stalled"]
    assert stalls, [(e.kind, e.detail) for e in log.events()]
    assert sum(float(re.search(r"for ([0-9.]+) s", e.detail).group(1)) for e in stalls) == pytest.approx(0.4, abs=0.1)
    assert int(log.metadata["host_stalls"]["stalls"]) >= 1
    assert float(log.metadata["host_stalls"]["lost_s"]) == pytest.approx(0.4, abs=0.1)


def test_devices_quiet_while_the_bench_runs_are_still_a_telemetry_timeout(tmp_path):
    code, result, err, log = _freeze_a_run(tmp_path, "devices", 0.4)
    assert code == 3 and result["end_cause"] == "telemetry_timeout", err
    assert log.complete


def test_a_bench_quiet_while_the_devices_run_still_trips_their_watchdog(tmp_path):
    code, result, err, log = _freeze_a_run(tmp_path, "bench", 0.6)
    assert code == 3 and result["end_cause"] == "device_fault", err
    assert "watchdog" in result["detail"]
    assert log.complete
