"""bench plan and bench history: three simulated units whose backlash differs, drift from a unit's first
acceptance, a plan interrupted by Ctrl-C, and malformed plans refused before anything moves."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from bench import planfile
from bench.cli import cli
from bench.history import Store, store_path

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "RERUN_ANALYTICS": "0", "EMA_BENCH_RUN_TELEMETRY_TIMEOUT_S": "5"}

TRIANGLE = """name = "backlash-fast"
duration_s = 5.0
controller = "pid"
[reference]
kind = "triangle"
amplitude_rad = 0.1
frequency_hz = 0.4
[load]
kind = "damper"
damping_nms_per_rad = 20.0
[limits]
max_error_rad = { max = 0.02 }
"""
PLAN = """name = "unit-test"
description = "a small step and a backlash triangle"
[unit]
part_number = "EMA-30"
[[step]]
name = "small-step"
profile = "step-small.toml"
on_fail = "continue"
[[step]]
name = "backlash"
profile = "backlash-fast.toml"
"""
STEP = """name = "step-small"
duration_s = 0.5
controller = "pid"
[reference]
kind = "step"
amplitude_rad = 0.05
[limits]
overshoot_pct = { max = 5.0 }
"""


@pytest.fixture(scope="module")
def plan_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("plan")
    (d / "backlash-fast.toml").write_text(TRIANGLE)
    (d / "step-small.toml").write_text(STEP)
    (d / "unit-test.toml").write_text(PLAN)
    return d


def _plan(plan_dir, out, serial, alpha, *extra):
    cmd = [sys.executable, "-m", "bench", "plan", str(plan_dir / "unit-test.toml"), "--unit", serial, "--fast",
           "--output-dir", str(out), "--rig", f"alpha_rad={alpha}", "--json", *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=300)
    return proc.returncode, (json.loads(proc.stdout) if proc.stdout.strip() else None), proc.stderr


@pytest.fixture(scope="module")
def fleet(plan_dir, tmp_path_factory):
    """Three units whose gear backlash grows, then the first unit again, worn to the third's backlash."""
    out = tmp_path_factory.mktemp("fleet")
    results = {}
    for serial, alpha in (("SN-1", 0.02), ("SN-2", 0.025), ("SN-3", 0.03)):
        results[serial] = _plan(plan_dir, out, serial, alpha, "--batch", "B1")
    results["SN-1 worn"] = _plan(plan_dir, out, "SN-1", 0.03, "--batch", "B1")
    return out, results


def test_each_plan_run_passes_and_reports(fleet):
    out, results = fleet
    for name, (code, data, err) in results.items():
        assert code == 0, (name, err)
        assert data["passed"] and [s["status"] for s in data["steps"]] == ["passed", "passed"]
        assert data["unit"]["batch"] == "B1" and data["unit"]["part_number"] == "EMA-30"
        assert set(data["devices"]) == {"ema_identity", "load_sim_identity"} and data["software_version"]
        assert Path(data["html"]).is_file() and Path(data["folder"], "plan.json").is_file()
        for step in data["steps"]:
            assert Path(step["mcap"]).parent == Path(data["folder"])


def test_the_history_holds_every_run_and_the_backlash_trend_follows_the_hardware(fleet):
    out, _ = fleet
    with Store(store_path(out)) as store:
        runs = store.runs()
        assert len(runs) == 8 and len(store.plan_runs()) == 4
        widths = {}
        for r in store.runs(profile="backlash-fast"):
            widths.setdefault(r["unit_serial"], []).append(r["metrics"]["backlash_width_motor_rad"])
    # the estimate tracks 2·alpha within 5 %
    for serial, alphas in (("SN-1", (0.02, 0.03)), ("SN-2", (0.025,)), ("SN-3", (0.03,))):
        assert widths[serial] == pytest.approx([2 * a for a in alphas], rel=0.05), serial


def test_drift_from_the_first_acceptance_is_flagged_where_it_should_be(fleet):
    out, results = fleet
    worn = results["SN-1 worn"][1]
    flagged = {d["metric"]: d for d in worn["drift"] if d["flagged"]}
    assert flagged["backlash_width_motor_rad"]["change"] == pytest.approx(0.5, abs=0.08)
    # a wider gap also lets the PID hunt further: its limit cycle may drift with it, nothing else
    assert set(flagged) <= {"backlash_width_motor_rad", "limit_cycle_rad"}
    for serial in ("SN-1", "SN-2", "SN-3"):  # a first acceptance has nothing to drift from
        assert not any(d["flagged"] for d in results[serial][1]["drift"])
    runner = CliRunner()
    table = runner.invoke(cli, ["history", "--dir", str(out), "--unit", "SN-1", "--json"])
    assert table.exit_code == 0, table.output
    data = json.loads(table.output)
    assert len(data["runs"]) == 4 and any(d["flagged"] for d in data["drift"])
    plot = runner.invoke(cli, ["history", "--dir", str(out), "--plot", "backlash_width_motor_rad"])
    assert plot.exit_code == 0 and (out / "history_backlash_width_motor_rad.png").is_file(), plot.output


def test_history_index_finds_runs_made_before_the_store(fleet, tmp_path):
    out, _ = fleet
    result = CliRunner().invoke(cli, ["history", "index", str(out), "--dir", str(tmp_path)])
    assert result.exit_code == 0 and "indexed 8 run(s)" in result.output, result.output
    again = CliRunner().invoke(cli, ["history", "index", str(out), "--dir", str(tmp_path)])
    assert "indexed 0 run(s), 8 already there" in again.output


def test_a_plan_interrupted_by_ctrl_c_keeps_its_finished_steps_and_says_where_it_stopped(plan_dir, tmp_path):
    (plan_dir / "long.toml").write_text(PLAN.replace('name = "unit-test"', 'name = "long"')
                                        .replace("backlash-fast.toml", "backlash-slow.toml"))
    (plan_dir / "backlash-slow.toml").write_text(TRIANGLE.replace("duration_s = 5.0", "duration_s = 30.0")
                                                 .replace('"backlash-fast"', '"backlash-slow"'))
    cmd = [sys.executable, "-m", "bench", "plan", str(plan_dir / "long.toml"), "--unit", "SN-9", "--realtime",
           "--output-dir", str(tmp_path), "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                            start_new_session=True)
    deadline = time.monotonic() + 120
    store = store_path(tmp_path)
    while time.monotonic() < deadline:  # wait until the second step's log exists: the step is under way
        if list(tmp_path.glob("plans/*/*backlash-slow*.mcap")):
            break
        time.sleep(0.2)
    time.sleep(2.0)
    os.killpg(proc.pid, signal.SIGINT)  # a terminal's Ctrl-C: the whole process group
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 3, err
    data = json.loads(out)
    assert data["stopped_at"] == "backlash (SIGINT)" and not data["passed"]
    assert [s["status"] for s in data["steps"]] == ["passed", "aborted"]
    with Store(store) as s:
        runs = s.runs()
        assert [r["end_cause"] for r in runs] == ["complete", "operator"]
        assert s.plan_runs()[0]["stopped_at"] == "backlash (SIGINT)"


@pytest.mark.parametrize("mutate, message", [
    (lambda t: t.replace("backlash-fast.toml", "no-such.toml"), "no profile 'no-such.toml'"),
    (lambda t: t + '[[step]]\nprofile = "step"\nname = "x"\nset = { nope = 1 }\n', "unknown parameter 'nope'"),
    (lambda t: t + '[[step]]\nprofile = "step"\nname = "y"\non_fail = "pray"\n', "on_fail"),
    (lambda t: t.replace('name = "backlash"', 'name = "small-step"'), "two steps are named"),
    (lambda t: t + "colour = 1\n", "unknown key 'step[2].colour'"),
])
def test_a_malformed_plan_is_refused_before_anything_moves(plan_dir, tmp_path, mutate, message):
    bad = plan_dir / f"bad_{abs(hash(message))}.toml"
    bad.write_text(mutate(PLAN))
    result = CliRunner().invoke(cli, ["plan", str(bad), "--unit", "SN-1", "--output-dir", str(tmp_path)])
    assert result.exit_code == 2 and message in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "plans").exists()


def test_a_missing_serial_with_no_terminal_is_one_line(plan_dir, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "bench", "plan", str(plan_dir / "unit-test.toml"), "--output-dir",
                           str(tmp_path)], capture_output=True, text=True, env=ENV, stdin=subprocess.DEVNULL, timeout=60)
    assert proc.returncode == 2 and "serial number is missing" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not (tmp_path / "plans").exists()


def test_the_built_in_plans_load():
    assert set(planfile.builtin_names()) >= {"acceptance", "quick"}
    acceptance = planfile.load("acceptance")
    kinds = [s.profile.reference.kind for s in acceptance.steps]
    assert kinds == ["chirp", "step", "step", "sinusoid", "chirp", "triangle"]


def test_a_plain_run_is_indexed_too(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "bench", "run", "step", "--duration", "0.3", "--fast", "--output-dir",
                           str(tmp_path), "--unit", "serial=SN-5", "--json"], capture_output=True, text=True, env=ENV,
                          timeout=120)
    assert proc.returncode in (0, 1), proc.stderr
    with Store(store_path(tmp_path)) as store:
        (run,) = store.runs()
    assert run["unit_serial"] == "SN-5" and run["profile"] == "step" and run["plan"] is None
    # indexed as it ended, from the runner's own metrics: the same record as one read from the log alone
    from bench.history import record_of

    full = record_of(run["path"])
    assert run["metrics"] == pytest.approx(full.metrics)
    assert {k: run[k] for k in full.values} == full.values
