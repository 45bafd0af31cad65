"""Live and afterwards in Rerun: the .rrd verifies and holds the planned entities; replay equals live;
events sit at their device's time; the verdict, the limits and the x-y plots as planned."""

import json
import os
import re
import shutil
import subprocess
from collections import Counter

import pytest
from click.testing import CliRunner

from bench import replay
from bench.cli import cli
from bench.config import load_config
from bench.devices import open_devices
from bench.recorder import Recorder
from bench.rerun_sink import parse_mode
from bench.runner import Runner
from bench.errors import BenchError
from profiles import model
from probe import Probe
from sim_backend.params import SimParams

RERUN = shutil.which("rerun")
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}
SERIES = ("/flap/theta_s", "/flap/theta_s_ref", "/error/tracking", "/backlash/delta", "/current/i_q",
          "/current/i_q_ref", "/current/i_d", "/voltage/u_q", "/voltage/u_d", "/controller/omega_ref_rad_s",
          "/controller/speed_int_a")
ENTITIES = SERIES + ("/phase_plane/trajectory", "/backlash_loop/trajectory", "/phase_plane/limits",
                     "/backlash_loop/limits", "/verdict", "/events")

needs_rerun = pytest.mark.skipif(RERUN is None, reason="the rerun CLI (rerun-sdk) is not installed")


def rows_per_entity(rrd) -> Counter:
    out = subprocess.run([RERUN, "rrd", "print", str(rrd)], env=ENV, capture_output=True, text=True, timeout=120).stdout
    rows = Counter()
    for n, entity in re.findall(r"with (\d+) rows \([^)]*\) - (\S+)", out):
        rows[entity] += int(n)
    return rows


ROOTS = ("/flap", "/error", "/current", "/voltage", "/controller", "/load", "/backlash", "/phase_plane", "/verdict",
         "/events")


def ours(rows: Counter) -> dict:
    """The recording's entities (not the blueprint's, whose containers and views have random ids)."""
    return {e: n for e, n in rows.items() if e.startswith(ROOTS)}


@needs_rerun
def test_a_run_streamed_to_an_rrd_verifies_and_holds_every_entity(tmp_path):
    rrd = tmp_path / "live.rrd"
    res = CliRunner().invoke(cli, ["run", "step", "--rerun", f"save:{rrd}", "--json", "--output-dir", str(tmp_path)],
                             env={"RERUN_ANALYTICS": "0"})
    assert res.exit_code == 0, res.output
    assert subprocess.run([RERUN, "rrd", "verify", str(rrd)], env=ENV, capture_output=True).returncode == 0
    rows = rows_per_entity(rrd)
    for entity in ENTITIES:
        assert entity in rows, entity
    for entity in SERIES:
        assert rows[entity] == 2001, (entity, rows[entity])  # one row per sample (2 s at 1 kHz), one for the style
    # the trajectories: a strip per quarter second, each at its last sample (8), plus the style row
    assert 8 <= rows["/phase_plane/trajectory"] <= 10
    assert rows["/verdict"] >= 3  # waiting, running (per batch), the verdict
    assert rows["/events"] >= 9  # the state transitions, the end, the verdict
    assert not [e for e in rows if e.startswith("/load")]  # the step has no load: no load panel, no load data
    assert rows["/flap/limits/0"] == 3  # a line: its style and two points, at 0 and at the run's end


def run_live(tmp_path, name: str, duration_s: float) -> Probe:
    """A run through the Runner with a Probe listener, logged as bench run logs it (the profile attached)."""
    config = load_config(None, env={}, overrides={"run.output_dir": str(tmp_path)})
    recorder = Recorder(tmp_path / "run.mcap")
    prof = model.load(name)
    recorder.metadata("run", {"profile": name, "controller": prof.controller, "duration_s": duration_s})
    recorder.attachment(f"{name}.toml", "application/toml", model.resolve(name).read_bytes())
    devices = open_devices(config)
    live = Probe()
    try:
        Runner(devices, config, recorder, listeners=[live]).run(prof.with_duration(duration_s), SimParams())
    finally:
        devices.close()
        recorder.close()
    return live


def test_replay_feeds_the_sinks_what_the_live_run_fed_them(tmp_path):
    live = run_live(tmp_path, "multistep", 1.0)
    for from_raw in (False, True):
        data = replay.load(str(tmp_path / "run.mcap"), from_raw=from_raw)
        again = Probe()
        replay.feed(data, again)
        assert again.ema == [tuple(s) for s in live.ema]  # every field, host receive time included
        assert again.load == [tuple(s) for s in live.load]
        assert again.events == live.events  # at the same device times
        assert again.identities == [(d, {k: str(v) for k, v in i.items()}) for d, i in live.identities]
        (want,), (got,) = live.ends, again.ends
        assert (got.end_cause, got.detail, got.passed, got.metrics) == (want.end_cause, want.detail, want.passed,
                                                                         want.metrics)
        assert [(v.metric, v.passed) for v in got.verdicts] == [(v.metric, v.passed) for v in want.verdicts]


def test_device_events_sit_at_their_own_devices_latest_sample(tmp_path):
    """Each device's events at the time of the last sample that device sent before them (its status
    frames follow its samples on its link), not at the other device's or the host's arrival time."""
    live = run_live(tmp_path, "chirp", 0.5)
    latest = {"ema": 0.0, "load_sim": 0.0}
    checked = Counter()
    for kind, item in live.order:
        if kind != "event":
            latest[kind] = item
            continue
        if item.source in latest:
            assert item.t_s == latest[item.source], (item, latest)
            checked[item.source] += 1
    assert checked["ema"] >= 3 and checked["load_sim"] >= 3
    last_load = live.load[-1].t_s
    stopping = [e for e in live.events if e.source == "load_sim" and "running -> stopping" in e.detail]
    assert stopping and stopping[0].t_s == last_load == pytest.approx(0.499)


@needs_rerun
def test_replay_to_an_rrd_matches_the_live_rrd(tmp_path):
    live = tmp_path / "live.rrd"
    res = CliRunner().invoke(cli, ["run", "triangle", "--duration", "1", "--rerun", f"save:{live}", "--json",
                                   "--output-dir", str(tmp_path)], env={"RERUN_ANALYTICS": "0"})
    assert res.exit_code in (0, 1), res.output
    path = json.loads(res.stdout)["mcap"]
    for extra, name in (([], "replay.rrd"), (["--from-raw"], "raw.rrd")):
        res = CliRunner().invoke(cli, ["replay", path, "--rerun", f"save:{tmp_path / name}", *extra],
                                 env={"RERUN_ANALYTICS": "0"})
        assert res.exit_code == 0, res.output
        assert subprocess.run([RERUN, "rrd", "verify", str(tmp_path / name)], env=ENV, capture_output=True).returncode == 0
        got, want = ours(rows_per_entity(tmp_path / name)), ours(rows_per_entity(live))
        assert got == want  # every entity: series, limits, marks, strips, verdict documents, events
    # the raw frames, decoded again, give the very data the logged telemetry does
    compare = subprocess.run([RERUN, "rrd", "compare", "--unordered", str(tmp_path / "replay.rrd"), str(tmp_path / "raw.rrd")],
                             env=ENV, capture_output=True, text=True)
    assert compare.returncode == 0, compare.stderr[-2000:]


def test_bad_rerun_options_are_one_line():
    with pytest.raises(BenchError, match="expected --rerun one of"):
        parse_mode("window")
    with pytest.raises(BenchError, match="needs a target"):
        parse_mode("save")
    assert parse_mode("save run.rrd") == parse_mode("save:run.rrd") == ("save", "run.rrd")
    assert parse_mode("connect:rerun+http://127.0.0.1:9876/proxy") == ("connect", "rerun+http://127.0.0.1:9876/proxy")
    assert parse_mode("serve") == ("serve", None)
    res = CliRunner().invoke(cli, ["run", "step", "--rerun", "window"])
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1


@needs_rerun
def test_serve_binds_the_loopback_only(tmp_path):
    res = CliRunner().invoke(cli, ["run", "step", "--duration", "0.3", "--rerun", "serve:19877", "--json",
                                   "--output-dir", str(tmp_path)], env={"RERUN_ANALYTICS": "0"})
    assert res.exit_code in (0, 1), res.output
    # the server's URL: /proxy up to rerun-sdk 0.46, /relay from 0.47
    assert re.search(r"rerun\+http://127\.0\.0\.1:19877/(proxy|relay)", res.stderr), res.stderr
