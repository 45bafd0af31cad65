"""Live and afterwards in Rerun: the .rrd verifies and holds the blueprint's entities; replay equals live."""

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
from sim_backend.params import SimParams

RERUN = shutil.which("rerun")
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}
ENTITIES = ("/flap/theta_s", "/flap/theta_s_ref", "/error/tracking", "/backlash/delta", "/backlash/loop",
            "/current/i_q", "/current/i_q_ref", "/current/i_d", "/voltage/u_q", "/voltage/u_d", "/load/torque_cmd",
            "/load/torque_meas", "/controller/omega_ref_rad_s", "/controller/speed_int_a", "/phase_plane", "/events")

needs_rerun = pytest.mark.skipif(RERUN is None, reason="the rerun CLI (rerun-sdk) is not installed")


def rows_per_entity(rrd) -> Counter:
    out = subprocess.run([RERUN, "rrd", "print", str(rrd)], env=ENV, capture_output=True, text=True, timeout=120).stdout
    rows = Counter()
    for n, entity in re.findall(r"with (\d+) rows \([^)]*\) - (\S+)", out):
        rows[entity] += int(n)
    return rows


class Capture:
    """A sink that keeps what it is given."""

    def __init__(self):
        self.ema, self.load, self.events = [], [], []

    def on_ema(self, s):
        self.ema.append(s)

    def on_load(self, s):
        self.load.append(s)

    def on_event(self, t_s, source, kind, detail):
        self.events.append((source, kind, detail))

    def on_ema_columns(self, c):
        self.ema += [tuple(row) for row in zip(*c.values())]

    def on_load_columns(self, c):
        self.load += [tuple(row) for row in zip(*c.values())]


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
        if entity != "/events":
            assert rows[entity] == 2000, (entity, rows[entity])  # one row per sample: 2 s at 1 kHz
    assert rows["/events"] >= 8  # the state transitions, the end


def test_replay_feeds_the_sinks_what_the_live_run_fed_them(tmp_path):
    config = load_config(None, env={}, overrides={"run.output_dir": str(tmp_path)})
    recorder = Recorder(tmp_path / "run.mcap")
    devices = open_devices(config)
    live = Capture()
    try:
        Runner(devices, config, recorder, sinks=[live]).run(model.load("multistep").with_duration(1.0), SimParams())
    finally:
        devices.close()
        recorder.close()
    for from_raw in (False, True):
        data = replay.load(str(tmp_path / "run.mcap"), from_raw=from_raw)
        again = Capture()
        replay.feed(data, again)
        assert again.ema == [tuple(s) for s in live.ema]  # every field, host receive time included
        assert again.load == [tuple(s) for s in live.load]
        assert again.events == live.events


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
        got, want = rows_per_entity(tmp_path / name), rows_per_entity(live)
        assert {e: got[e] for e in ENTITIES} == {e: want[e] for e in ENTITIES}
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
    assert "rerun+http://127.0.0.1:19877/proxy" in res.stderr
