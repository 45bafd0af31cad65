"""`bench tune`: the search under constraints, its parameter file (for `bench sim --params`), its table."""

import json
import math
import shlex
import textwrap

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from bench.cli import cli

RUN_COLUMNS = {"worker", "wall_time_s", "finished_ns"}

TUNE = """
    name = "t"
    seed = 3
    profiles = ["step", "sine.toml"]
    controllers = ["pid"]
    duration_s = 0.8

    [parameters]
    pid_pos_kp_per_s = { min = 10.0, max = 120.0, log = true }
    pid_vel_ff = { min = 0.0, max = 1.0 }

    [tune]
    trials = 10
    sampler = "SAMPLER"
    objective = [{ metric = "rms_error_rad", profile = "sine" }]
    constraints = [{ metric = "overshoot_pct", profile = "step", max = "baseline" }]
    baseline = [{ name = "pid", controller = "pid" }, { name = "no_ff", controller = "pid", set = { pid_vel_ff = 0.0 } }]
"""

SINE = """
    name = "sine"
    duration_s = 2.0
    [reference]
    kind = "sinusoid"
    amplitude_rad = 0.1
    frequency_hz = 2.0
    [limits]
    peak_iq_a = { max = 13.5 }
"""


def invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def study(tmp_path, sampler="tpe", text=None):
    (tmp_path / "sine.toml").write_text(textwrap.dedent(SINE))
    path = tmp_path / "tune.toml"
    path.write_text(textwrap.dedent(text if text is not None else TUNE.replace("SAMPLER", sampler)))
    return path


def test_the_best_trial_meets_the_constraints_and_its_file_reproduces_it(tmp_path):
    path = study(tmp_path)
    out, best_file = tmp_path / "trials.parquet", tmp_path / "best.toml"
    res = invoke("tune", path, "--out", out, "--best", best_file, "--workers", 2, "--json")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    rows = pq.read_table(out).to_pylist()
    assert len(rows) == (10 + 2) * 2  # every trial and both baselines, on both profiles
    trials = {r["trial"]: r for r in rows if r["trial"] is not None and r["profile"] == "sine"}
    feasible = [r for r in trials.values() if r["feasible"]]
    assert s["feasible"] == len(feasible) >= 1
    assert s["best"]["objective"] == min(r["objective"] for r in feasible) == trials[s["best"]["trial"]]["metric.rms_error_rad"]
    step_base = min(s["baselines"][b]["step"]["overshoot_pct"] for b in ("pid", "no_ff"))
    assert s["best"]["metrics"]["step"]["overshoot_pct"] <= step_base
    # infeasible trials are exactly those whose step overshoots the baselines'
    step_rows = {r["trial"]: r for r in rows if r["trial"] is not None and r["profile"] == "step"}
    for n, r in step_rows.items():
        assert r["feasible"] == (r["metric.overshoot_pct"] <= step_base and r["passed"] is not False
                                 and trials[n]["passed"] is not False)
    # the file is what bench sim takes, and gives the same numbers
    again = json.loads(invoke("sim", tmp_path / "sine.toml", "--duration", 0.8, "--controller", "pid",
                              "--params", best_file, "--json").stdout)
    assert again["metrics"]["rms_error_rad"] == s["best"]["objective"]
    # the trials table reports like a sweep's, each baseline apart; a baseline's line carries its own --set
    rep = json.loads(invoke("sweep", "report", out, "--out", tmp_path / "rep", "--json").stdout)
    labels = {g["controller"] for g in rep["groups"]}
    assert labels == {"pid", "pid (baseline pid)", "pid (baseline no_ff)"}
    (w,) = [w for w in rep["worst"] if w["controller"] == "pid (baseline no_ff)" and w["profile"] == "step"
            and w["limit"] == "overshoot_pct"]
    argv = shlex.split(w["command"])
    assert "pid_vel_ff=0.0" in argv and not any("None" in a for a in argv)
    assert json.loads(invoke(*argv[1:], "--json").stdout)["metrics"]["overshoot_pct"] == w["value"]


def test_cma_es_searches_the_same_space_and_a_seed_repeats_the_search(tmp_path):
    path = study(tmp_path, "cmaes")
    tables = []
    for name in ("a", "b"):
        res = invoke("tune", path, "--out", tmp_path / f"{name}.parquet", "--best", tmp_path / f"{name}.toml",
                     "--workers", 1)
        assert res.exit_code in (0, 1), res.output
        t = pq.read_table(tmp_path / f"{name}.parquet")
        tables.append({c: t.column(c).to_pylist() for c in t.schema.names if c not in RUN_COLUMNS})
    assert tables[0] == tables[1]
    kp = [v for v in tables[0]["param.pid_pos_kp_per_s"] if v is not None and not math.isnan(v)]
    assert len(kp) == 20 and all(10.0 <= v <= 120.0 for v in kp)


@pytest.mark.parametrize("edit, words", [
    (lambda b: b.replace('sampler = "tpe"', 'sampler = "grid"'), ["tune.sampler", "cmaes"]),
    (lambda b: b.replace('metric = "rms_error_rad"', 'metric = "rms"'), ["tune.objective[0].metric", "rms_error_rad"]),
    (lambda b: b.replace('profile = "sine" }]', 'profile = "nope" }]'), ["tune.objective[0].profile", "sine"]),
    (lambda b: b.split("baseline = [")[0], ["baseline", "names none"]),
    (lambda b: b.replace("trials = 10", "trials = 0"), ["tune.trials"]),
    (lambda b: b.replace('controllers = ["pid"]', 'controllers = ["pid", "cnftsmc"]'), ["one controller"]),
    (lambda b: b.replace("pid_vel_ff = { min = 0.0, max = 1.0 }", '"reference.amplitude_rad" = { min = 0.1, max = 1 }'),
     ["parameters.reference.amplitude_rad", "profile fields"]),
    (lambda b: b.replace("pid_vel_ff = { min = 0.0, max = 1.0 }", "pid_vel_ff = { distribution = 'normal', std = 0.1 }"),
     ["parameters.pid_vel_ff", "normal"]),
    (lambda b: b.replace("set = { pid_vel_ff = 0.0 }", "set = { pid_vel_ff = 'x' }"), ["tune.baseline[1].set", "number"]),
    (lambda b: b.split("[tune]")[0], ["missing required table 'tune'"]),
])
def test_a_bad_tune_table_is_one_line_exit_2(tmp_path, edit, words):
    path = study(tmp_path, text=edit(TUNE.replace("SAMPLER", "tpe")))
    res = invoke("tune", path, "--out", tmp_path / "t.parquet")
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in res.output
    for w in words:
        assert w in lines[0]
    assert not (tmp_path / "t.parquet").exists()


def test_a_search_kept_in_a_storage_goes_on_with_resume(tmp_path):
    path = study(tmp_path, text=TUNE.replace("SAMPLER", "tpe").replace("trials = 10", "trials = 3"))
    out, db = tmp_path / "trials.parquet", f"sqlite:///{tmp_path / 'search.db'}"
    res = invoke("tune", path, "--out", out, "--workers", 1, "--resume")
    assert res.exit_code == 2 and "--storage" in res.stderr
    assert invoke("tune", path, "--out", out, "--workers", 1, "--storage", db).exit_code in (0, 1)
    res = invoke("tune", path, "--out", out, "--workers", 1, "--storage", db, "--resume", "--json")
    assert res.exit_code in (0, 1), res.output
    rows = pq.read_table(out).to_pylist()
    assert sorted({r["trial"] for r in rows if r["trial"] is not None}) == list(range(6))
    assert len(rows) == (6 + 2) * 2  # the baselines once
    import optuna

    assert len(optuna.load_study(study_name="t", storage=db).trials) == 6
