"""Why the recorder may fork (bench/start_method.py): it does only while the process runs one thread,
which is the case in ``bench run``; with threads running it spawns, and the log writer behaves the
same (it ignores the stop signals, ends complete)."""

import json
import os
import signal
import threading

from click.testing import CliRunner

from bench import mcaplog, start_method
from bench.cli import cli
from bench.listener import Event
from bench.recorder import Recorder

ENV = {"RERUN_ANALYTICS": "0"}


def test_fork_with_one_thread_spawn_with_more():
    assert start_method.context().get_start_method() == "fork"
    stop = threading.Event()
    other = threading.Thread(target=stop.wait, name="other")
    other.start()
    try:
        assert start_method.context().get_start_method() == "spawn"
    finally:
        stop.set()
        other.join()


def record(path, expect: str) -> mcaplog.RunLog:
    recorder = Recorder(path)
    try:
        assert recorder.start_method == expect
        for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # as a Ctrl-C to the group would
            os.kill(recorder._process.pid, signum)
        recorder.metadata("run", {"profile": "step"})
        recorder.on_event(Event(0.5, "host", "state", "", "running", 123))
        recorder.sync()
        assert recorder._process.is_alive()
    finally:
        recorder.close()
    assert recorder.error is None and recorder._process.exitcode == 0
    return mcaplog.read(path)


def test_the_log_writer_ignores_the_stop_signals_whether_forked_or_spawned(tmp_path):
    forked = record(tmp_path / "forked.mcap", "fork")
    stop = threading.Event()
    other = threading.Thread(target=stop.wait, name="other")
    other.start()
    try:
        spawned = record(tmp_path / "spawned.mcap", "spawn")
    finally:
        stop.set()
        other.join()
    for log in (forked, spawned):
        assert log.complete and log.metadata["run"] == {"profile": "step"}
        ((_, event),) = log.messages["/events"]
        assert (event.t_s, event.state, event.host_time_ns) == (0.5, "running", 123)


def test_bench_run_forks(tmp_path, monkeypatch):
    """They start their helper processes before any thread of theirs: a change of order would show here."""
    used = []
    context = start_method.context

    def spy():
        ctx = context()
        used.append(ctx.get_start_method())
        return ctx

    monkeypatch.setattr(start_method, "context", spy)
    res = CliRunner().invoke(cli, ["run", "step", "--duration", "0.3", "--json", "--output-dir", str(tmp_path)],
                             env=ENV)
    assert res.exit_code in (0, 1), res.output  # complete (a short step may fail its limits)
    assert json.loads(res.stdout)["end_cause"] == "complete"
    assert used == ["fork"]
