"""The host's heartbeat on a file descriptor is sent by a compiled loop without the interpreter's lock
(drivers/heartbeat.py): the frames the line carries are the codec's and the envelope's, counter and host
state as a Python beat sends them; the log's taps see each one; a thread holding the lock does not delay
them; an interpreter silent for good stops them; and a bench run whose interpreter is starved for 0.6 s
no longer trips the devices' watchdog."""

import errno
import json
import os
import subprocess
import sys
import threading
import time
import tty
from itertools import pairwise
from pathlib import Path

import pytest
from run_helpers import ENV, wait_for_file

from bench import mcaplog
from drivers import catalogue, heartbeat
from drivers.framing import Deframer
from drivers.link import Link
from drivers.pty import open_pty
from drivers.serial_transport import SerialTransport

HB = 0x020  # HOST_HEARTBEAT


def _far_end(port):
    fd = os.open(port.slave_path, os.O_RDWR | os.O_NOCTTY)
    tty.setraw(fd)
    return fd


def _read_all(fd) -> bytes:
    out = b""
    os.set_blocking(fd, False)
    try:
        while True:
            out += os.read(fd, 65536)
    except BlockingIOError:
        return out


@pytest.fixture
def line():
    port = open_pty()
    link = Link(SerialTransport(port))
    far = _far_end(port)
    taps = []
    link.add_tap(lambda f: taps.append(f) if f.arbitration_id == HB else None)
    yield link, far, taps
    link.close()
    os.close(far)


def test_the_compiled_beat_sends_the_codecs_frames_counting_with_the_host_state(line):
    link, far, taps = line
    link.host_state = catalogue.HostState.ARMED
    link.acquire_heartbeat(0.01)
    time.sleep(0.3)
    link.host_state = catalogue.HostState.RUNNING
    time.sleep(0.3)
    link.release_heartbeat()
    assert link.heartbeat_priority.endswith("without the interpreter lock")
    frames = [f for f in Deframer().feed(_read_all(far)) if f[0] == HB]
    codec = link.codec["HOST_HEARTBEAT"]
    values = [codec.decode(data) for _, data in frames]
    assert len(values) >= 30
    assert [v[0] for v in values] == [k & 0xFF for k in range(len(values))]  # the counter, from 0, none skipped
    states = [v[1] for v in values]
    assert states[0] == catalogue.HostState.ARMED and states[-1] == catalogue.HostState.RUNNING
    assert states == sorted(states)  # one change, no frame of another state
    # the taps (the log) see every beat written, with the time it was written
    assert [f.data for f in taps] == [data for _, data in frames]
    gaps = [(b.host_time_ns - a.host_time_ns) / 1e9 for a, b in pairwise(taps)]
    assert sorted(gaps)[len(gaps) // 2] == pytest.approx(0.01, abs=0.003)
    assert link.frames_tx == len(frames)


def test_a_thread_holding_the_interpreter_lock_does_not_hold_the_beat_up(line):
    """A busy thread with a 0.5 s switch interval keeps every other Python thread waiting up to 0.5 s (the
    Python beat's gap then: 502 ms measured); the compiled beat keeps its period."""
    link, far, taps = line
    link.acquire_heartbeat(0.05)
    time.sleep(0.2)
    before = sys.getswitchinterval()
    sys.setswitchinterval(0.5)
    try:
        end = time.perf_counter() + 0.6
        while time.perf_counter() < end:
            pass
    finally:
        sys.setswitchinterval(before)
    time.sleep(0.2)
    link.release_heartbeat()
    times = [f.host_time_ns / 1e9 for f in taps]
    assert max(b - a for a, b in pairwise(times)) < 0.12  # 0.05 s, and scheduling's slack
    assert len(Deframer().feed(_read_all(far))) == len(taps)


def test_an_interpreter_silent_for_good_stops_the_beat(monkeypatch):
    """The loop beats on through the interpreter's stalls, not through its death: PYTHON_SILENT_S without
    a feed, and it sends nothing (a hung host is a host gone quiet)."""
    monkeypatch.setattr(heartbeat, "PYTHON_SILENT_S", 0.2)
    port = open_pty()
    transport = SerialTransport(port)
    far = _far_end(port)
    try:
        beat = heartbeat.native_beat(transport, Link(transport, autostart=False).codec["HOST_HEARTBEAT"], 7, 0.01)
        assert beat is not None
        runner = threading.Thread(target=beat.run)  # run, never fed again (no tender)
        runner.start()
        time.sleep(0.6)
        beat.stop()
        runner.join()
        beat.close()
        sent = beat.sent()
        assert 10 <= len(sent) <= 30  # about 0.2 s of beats at 10 ms, then none
        assert sent[-1][0] - sent[0][0] < 0.3e9
        assert len(Deframer().feed(_read_all(far))) == len(sent)
    finally:
        transport.shutdown()
        os.close(far)


def test_a_write_that_fails_is_counted_and_said_once():
    """A line whose far end is gone: each beat's write fails (EPIPE), the failure is told once with the OS's
    reason, and nothing is handed to the taps as sent."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    beat = heartbeat.NativeBeat(write_end, HB, lambda counter, state: bytes((counter, state)),
                                lambda frame_id, data: data, 7, 0.01)
    os.close(write_end)  # the loop writes to its own duplicate
    runner = threading.Thread(target=beat.run)
    runner.start()
    time.sleep(0.1)
    beat.stop()
    runner.join()
    beat.close()
    assert beat.sent() == []
    assert beat.new_failure() == os.strerror(errno.EPIPE)
    assert beat.new_failure() is None  # told once, until it fails again


def test_the_beat_writes_to_its_own_descriptor(line):
    link, _, _ = line
    link.acquire_heartbeat(0.01)
    time.sleep(0.05)
    fds = set(os.listdir("/proc/self/fd"))
    link.release_heartbeat()
    assert set(os.listdir("/proc/self/fd")) < fds  # its duplicate given back: a closed, reused number never gets a beat


def test_slcan_over_a_serial_line_beats_in_slcans_ascii():
    pytest.importorskip("can")
    from drivers.can_transport import CanTransport

    port = open_pty()
    far = _far_end(port)
    os.close(os.open(port.slave_path, os.O_RDWR))
    master_fd = port.master_fd
    transport = CanTransport("slcan", port.slave_path, bitrate=500_000)
    link = Link(transport)
    try:
        link.host_state = catalogue.HostState.RUNNING
        link.acquire_heartbeat(0.01)
        time.sleep(0.2)
        link.release_heartbeat()
        assert link.heartbeat_priority.endswith("without the interpreter lock")
        lines = [x for x in _read_all(master_fd).split(b"\r") if x.startswith(b"t020")]
        assert lines[:3] == [b"t020200%02X" % catalogue.HostState.RUNNING, b"t020201%02X" % catalogue.HostState.RUNNING,
                             b"t020202%02X" % catalogue.HostState.RUNNING]
    finally:
        link.close()
        os.close(far)
        port.close()


def test_a_python_transport_keeps_the_python_beat():
    pytest.importorskip("can")
    from drivers.can_transport import CanTransport

    transport = CanTransport("virtual", "hb-test")
    assert heartbeat.native_beat(transport, None, 7, 0.05) is None
    transport.shutdown()


# A bench run whose interpreter is starved: a thread of its own, once the test says so (a file appears),
# holds the interpreter's lock for 0.6 s with a 0.5 s switch interval. ``python`` beats as before the change.
STARVED = """
import os, runpy, sys, threading, time
if sys.argv[1] == "python":
    from drivers import heartbeat
    heartbeat.native_beat = lambda *a, **k: None
def starve():
    while not os.path.exists(os.environ["STARVE_FILE"]):
        time.sleep(0.01)
    sys.setswitchinterval(0.5)
    end = time.perf_counter() + 0.6
    while time.perf_counter() < end:
        pass
    sys.setswitchinterval(0.005)
threading.Thread(target=starve, daemon=True).start()
sys.argv = ["bench", *sys.argv[2:]]
runpy.run_module("bench", run_name="__main__")
"""


def _starved_run(tmp_path, beat: str):
    trigger = tmp_path / "starve"
    out = tmp_path / "logs"
    out.mkdir()
    proc = subprocess.Popen(
        [sys.executable, "-c", STARVED, beat, "run", "step", "--realtime", "--duration", "4", "--json",
         "--output-dir", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, **ENV, "STARVE_FILE": str(trigger)}, start_new_session=True)
    path = wait_for_file(out, proc=proc, min_bytes=150_000)
    trigger.touch()
    stdout, stderr = proc.communicate(timeout=60)
    return proc.returncode, json.loads(stdout), stderr, mcaplog.read(path)


def test_a_starved_interpreter_trips_the_watchdog_with_the_python_beat(tmp_path):
    code, result, err, log = _starved_run(tmp_path, "python")
    assert code == 3 and result["end_cause"] == "device_fault" and "watchdog" in result["detail"], (result, err)
    assert _longest_heartbeat_gap_s(log) > 0.25
    assert not log.metadata["ema_identity"]["heartbeat_scheduling"].endswith("without the interpreter lock")
    assert log.complete


def test_a_starved_interpreter_does_not_trip_the_watchdog_with_the_compiled_beat(tmp_path):
    code, result, err, log = _starved_run(tmp_path, "native")
    assert code in (0, 1) and result["end_cause"] == "complete", (result, err)
    assert result["samples"] == 4000 and result["dropped_samples"] == 0
    assert _longest_heartbeat_gap_s(log) < 0.25  # the devices' watchdog
    for device in ("ema", "load_sim"):  # the log says how the beat was sent
        assert log.metadata[f"{device}_identity"]["heartbeat_scheduling"].endswith("without the interpreter lock")
    assert log.complete


def _longest_heartbeat_gap_s(log) -> float:
    """The longest time between two heartbeats the host wrote on either line, from the recorded frames."""
    longest = 0.0
    for bus in {f[0] for f in log.frames()}:
        t = sorted(t for b, rx, fid, _, t in log.frames() if fid == HB and not rx and b == bus)
        longest = max([longest, *((b - a) / 1e9 for a, b in pairwise(t))])
    return longest


def test_the_loop_compiled_once_is_a_library_the_next_process_loads_without_llvmlite(tmp_path):
    """The first process compiles the IR (llvmlite) and keeps it linked as a shared library named by the IR;
    a later one loads that (no llvmlite); a damaged library is compiled and kept again."""
    root = Path(__file__).resolve().parent.parent
    code = ("import sys\nfrom drivers import heartbeat\nheartbeat._library_path = lambda: __import__('pathlib').Path("
            f"{str(tmp_path / 'beat.so')!r})\nheartbeat.prepare()\n"
            "print(type(heartbeat._LOOP[0]).__name__, 'llvmlite' in sys.modules)\n")

    def run() -> list[str]:
        out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        return out.stdout.split()

    assert run() == ["ExecutionEngine", "True"] and (tmp_path / "beat.so").exists()
    assert run() == ["CDLL", "False"]
    (tmp_path / "beat.so").write_bytes(b"damaged")
    assert run() == ["ExecutionEngine", "True"]
    assert run() == ["CDLL", "False"]


def test_a_line_full_for_the_moment_skips_beats_and_is_not_a_failure():
    """A non-blocking line whose far end has not read yet (EAGAIN): the beats are skipped and counted, not told as
    a failure (which ends a run), and they are written again once there is room."""
    import fcntl

    read_end, write_end = os.pipe()
    fcntl.fcntl(write_end, fcntl.F_SETFL, fcntl.fcntl(write_end, fcntl.F_GETFL) | os.O_NONBLOCK)
    filled = 0
    try:
        while True:
            filled += os.write(write_end, b"\x00" * 4096)
    except BlockingIOError:
        pass
    beat = heartbeat.NativeBeat(write_end, HB, lambda counter, state: bytes((counter, state)),
                                lambda frame_id, data: data, 7, 0.005)
    runner = threading.Thread(target=beat.run)
    runner.start()
    try:
        deadline = time.monotonic() + 5
        while beat.ctl[heartbeat.FAILED] < 3 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert beat.new_failure() is None and beat.skipped >= 3
        while filled > 0:  # room again
            filled -= len(os.read(read_end, 65536))
        deadline = time.monotonic() + 5
        while not beat.sent() and time.monotonic() < deadline:
            time.sleep(0.005)
    finally:
        beat.stop()
        runner.join()
        beat.close()
        os.close(read_end)
        os.close(write_end)
    assert beat.ctl[heartbeat.SENT] > 0
