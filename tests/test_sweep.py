"""`bench sweep`: study files refused up front, the samplers, the table (parts, resume), the executors."""

import json
import shlex
import os
import signal
import textwrap
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from bench.cli import cli
from bench.simrun import run_profile
from bench.study import executors, model, plan, table
from bench.study.sweep import run_sweep
from profiles import model as profile_model
from sim_backend.params import SimParams

# columns that say where and when a point ran, not what it computed
RUN_COLUMNS = {"worker", "wall_time_s", "finished_ns"}


def write_study(tmp_path, body: str, name: str = "study.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(body))
    return path


SMALL = """
    name = "small"
    seed = 7
    profiles = ["step"]
    controllers = ["pid", "cnftsmc"]
    duration_s = 0.3

    [sampling]
    method = "lhs"
    points = 6

    [parameters]
    k_t_nm_per_rad = { distribution = "relative", pct = 20 }
    "reference.amplitude_rad" = { min = 0.1, max = 1.0 }
"""


def invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def comparable(t):
    return {name: t.column(name).to_pylist() for name in t.schema.names if name not in RUN_COLUMNS}


# --- refused before any point runs

@pytest.mark.parametrize("body, words", [
    ("profiles = ['step']\n[parameters]\nnope = { min = 1, max = 2 }\n", ["parameters.nope", "unknown parameter"]),
    ("profiles = ['step']\n[parameters]\nk_t_nm_per_rad = { min = 200, max = 100 }\n",
     ["parameters.k_t_nm_per_rad", "min <= max"]),
    ("profiles = ['step']\n[parameters]\nsmc_gamma12 = { min = 1.2, max = 2.5 }\n",
     ["parameters.smc_gamma12", "2.5", "must be in"]),
    ("profiles = ['step']\n[parameters]\n'reference.frequency_hz' = { min = 1, max = 2 }\n",
     ["parameters.reference.frequency_hz", "step", "amplitude_rad"]),
    ("profiles = ['step']\n[sampling]\nmethod = 'lhs'\n", ["sampling.points"]),
    ("profiles = ['step']\n[sampling]\nmethod = 'sobol'\npoints = 3\n", ["sampling.method", "lhs"]),
    ("profiles = ['step']\n[parameters]\nalpha_rad = { distribution = 'relative', pct = 120 }\n", ["parameters.alpha_rad.pct"]),
    ("profiles = ['step']\n[parameters]\nalpha_rad = { distribution = 'normal' }\n", ["parameters.alpha_rad", "std"]),
    ("profiles = ['step']\n[parameters]\nalpha_rad = { min = 0.01, max = 0.03, stpes = 3 }\n", ["parameters.alpha_rad.stpes"]),
    ("profiles = ['step']\n[parameters]\nalpha_rad = { min = 0.01, max = 0.03 }\n", ["parameters.alpha_rad", "steps"]),
    ("profiles = ['step']\n[set]\nsmc_derivatives = 'magic'\n", ["set.smc_derivatives", "magic"]),
    ("profiles = ['nope']\n", ["profiles", "nope"]),
    ("profiles = ['step']\ncontrollers = ['lqr']\n", ["controllers", "lqr"]),
    ("profiles = ['step']\nsurprise = 1\n", ["surprise"]),
    ("profiles = ['step'\n", ["not valid TOML"]),
    # a normal draw that reaches a value the plant refuses (a negative inertia) is found before the study runs
    ("profiles = ['step']\n[sampling]\nmethod = 'montecarlo'\npoints = 500\n[parameters]\n"
     "j_flap_kgm2 = { distribution = 'normal', std_pct = 40 }\n", ["study.toml", "parameters.j_flap_kgm2", "must be in", "min/max"]),
])
def test_a_bad_study_is_one_line_exit_2_and_runs_nothing(tmp_path, body, words):
    study = write_study(tmp_path, body)
    out = tmp_path / "t.parquet"
    res = invoke("sweep", study, "--out", out)
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert "Traceback" not in res.output
    for w in words:
        assert w in lines[0]
    assert not out.exists() and not table.parts_dir(out).exists()


# --- the samplers

def test_grid_is_the_product_of_the_steps_for_every_profile_and_controller(tmp_path):
    study = model.load(write_study(tmp_path, """
        profiles = ["step", "sinusoid"]
        controllers = ["pid", "cnftsmc"]
        [parameters]
        k_t_nm_per_rad = { min = 100, max = 200, steps = 3 }
        smc_derivatives = { values = ["model", "difference"] }
    """))
    pts = plan.points(study)
    assert len(pts) == 3 * 2 * 2 * 2
    assert {p.values["k_t_nm_per_rad"] for p in pts} == {100.0, 150.0, 200.0}
    assert len({p.point_id for p in pts}) == len(pts)


def test_lhs_puts_one_point_in_each_stratum_of_every_parameter(tmp_path):
    study = model.load(write_study(tmp_path, """
        profiles = ["step"]
        seed = 3
        [sampling]
        method = "lhs"
        points = 20
        [parameters]
        k_t_nm_per_rad = { min = 100, max = 200 }
        alpha_rad = { distribution = "relative", pct = 10 }
    """))
    values = [s["step"] for s in plan.samples(study)]
    k = np.array([v["k_t_nm_per_rad"] for v in values])
    a = np.array([v["alpha_rad"] for v in values])
    assert sorted(np.floor((k - 100) / 100 * 20).astype(int)) == list(range(20))
    assert sorted(np.floor((a - 0.018) / 0.004 * 20).astype(int)) == list(range(20))


def test_monte_carlo_is_reproducible_from_the_seed_and_respects_its_distributions(tmp_path):
    body = """
        profiles = ["step"]
        seed = {seed}
        [sampling]
        method = "montecarlo"
        points = 4000
        [parameters]
        j_flap_kgm2 = {{ distribution = "normal", std_pct = 10, min = 0.3 }}
        alpha_rad = {{ distribution = "relative", pct = 20 }}
    """
    draws = [[s["step"] for s in plan.samples(model.load(write_study(tmp_path, body.format(seed=seed), f"s{seed}.toml")))]
             for seed in (1, 1, 2)]
    assert draws[0] == draws[1] and draws[0] != draws[2]
    j = np.array([d["j_flap_kgm2"] for d in draws[0]])
    a = np.array([d["alpha_rad"] for d in draws[0]])
    assert j.min() >= 0.3  # truncated at min
    assert np.median(j) == pytest.approx(0.4, rel=0.02)
    assert a.min() >= 0.016 and a.max() <= 0.024 and a.std() == pytest.approx(0.008 / np.sqrt(12), rel=0.05)


# --- a sweep through the CLI, into the table

def test_every_point_is_a_bench_sim_run_with_its_metrics_and_verdicts(tmp_path):
    study_path = write_study(tmp_path, SMALL)
    out = tmp_path / "small.parquet"
    res = invoke("sweep", study_path, "--out", out, "--workers", 2, "--json")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["points"] == summary["done"] == summary["rows"] == 12 and summary["errors"] == 0
    t = pq.read_table(out)
    assert t.num_rows == 12 and not table.parts_dir(out).exists()
    assert table.metadata(t)["digest"] == model.load(study_path).digest
    row = t.to_pylist()[5]
    # the oracle: the same point through bench sim's own function
    prof = profile_model.load("step").with_duration(0.3)
    prof = model.with_fields(prof, {"reference.amplitude_rad": row["param.reference.amplitude_rad"]})
    direct = run_profile(prof, SimParams(k_t_nm_per_rad=row["param.k_t_nm_per_rad"]), row["controller"])
    for name, value in direct.metrics.as_dict().items():
        assert row[f"metric.{name}"] == value
    for v in direct.verdicts:
        assert row[f"pass.{v.metric}"] == v.passed
    assert row["passed"] == direct.passed and row["seed"] == 7 and row["version"].startswith("0.")


def test_an_existing_table_needs_resume_or_force(tmp_path):
    study_path = write_study(tmp_path, SMALL)
    out = tmp_path / "small.parquet"
    assert invoke("sweep", study_path, "--out", out, "--workers", 1).exit_code == 0
    res = invoke("sweep", study_path, "--out", out)
    assert res.exit_code == 2 and "--resume" in res.stderr
    other = write_study(tmp_path, SMALL.replace("seed = 7", "seed = 8"), "other.toml")
    res = invoke("sweep", other, "--out", out, "--resume")
    assert res.exit_code == 2 and "different study" in res.stderr


def test_resume_runs_only_what_an_interrupted_study_left_out(tmp_path):
    study_path = write_study(tmp_path, SMALL)
    study = model.load(study_path)
    full = run_sweep(study, tmp_path / "full.parquet", executors.PoolExecutor(1))
    assert full.done == 12
    reference = pq.read_table(tmp_path / "full.parquet")
    # an interrupted study: a merged table with 4 points and a part file with 3 more, as a kill leaves them
    out = tmp_path / "cut.parquet"
    pq.write_table(reference.slice(0, 4), out)
    table.parts_dir(out).mkdir()
    pq.write_table(reference.slice(4, 3), table.parts_dir(out) / "part-000000.parquet")
    (table.parts_dir(out) / "part-000001.tmp").write_bytes(b"PAR1 half a part")  # killed mid-write: ignored
    assert table.read(out).num_rows == 7  # a report can read an interrupted table
    tally = run_sweep(study, out, executors.PoolExecutor(1), resume=True)
    assert (tally.skipped, tally.done) == (7, 5)
    assert comparable(pq.read_table(out)) == comparable(reference)


def test_a_point_that_cannot_be_simulated_is_a_row_with_its_error(tmp_path, monkeypatch):
    from bench.study import worker as worker_module

    study = model.load(write_study(tmp_path, """
        profiles = ["step"]
        controllers = ["pid"]
        duration_s = 0.2
        [parameters]
        pid_pos_kp_per_s = { values = [20.0, 40.0] }
    """))
    real = worker_module.run_profile

    def diverging_at_kp_20(profile, params, controller, rate):
        outcome = real(profile, params, controller, rate)
        if params.pid_pos_kp_per_s == 20.0:
            outcome.result.data["theta_s_true_rad"][-1] = float("nan")
        return outcome

    monkeypatch.setattr(worker_module, "run_profile", diverging_at_kp_20)
    tally = run_sweep(study, tmp_path / "t.parquet", executors.InlineExecutor())
    assert (tally.done, tally.errors) == (2, 1)
    rows = {r["param.pid_pos_kp_per_s"]: r for r in pq.read_table(tmp_path / "t.parquet").to_pylist()}
    assert "diverged" in rows[20.0]["error"] and rows[20.0]["passed"] is None and rows[20.0]["metric.rise_time_s"] is None
    assert rows[40.0]["error"] is None and rows[40.0]["metric.overshoot_pct"] is not None


# --- Dask: the same table, and a killed worker loses only its points

@pytest.fixture(scope="module")
def dask_offload_thread():
    """distributed keeps one offload thread for the life of the process: start it before the leak check looks."""
    distributed = pytest.importorskip("distributed")
    distributed.utils._offload_executor.submit(int).result()


@pytest.fixture
def cluster(dask_offload_thread):
    import distributed

    with distributed.LocalCluster(host="127.0.0.1", dashboard_address=None, n_workers=2, threads_per_worker=1,
                                  processes=True) as c:
        yield c


def test_dask_gives_the_pools_table_even_when_a_worker_is_killed_mid_study(tmp_path, cluster):
    study = model.load(write_study(tmp_path, SMALL.replace("points = 6", "points = 30")))
    run_sweep(study, tmp_path / "pool.parquet", executors.PoolExecutor(2))
    dask = executors.DaskExecutor(cluster.scheduler_address)
    killed = []

    def kill_one_worker(tally):
        if tally.done >= 8 and not killed:
            address, pid = sorted(dask._client.run(os.getpid).items())[0]
            os.kill(pid, signal.SIGKILL)
            killed.append(address)

    tally = run_sweep(study, tmp_path / "dask.parquet", dask, batch=2, on_progress=kill_one_worker)
    assert killed and tally.done == 60 and tally.errors == 0
    got, want = pq.read_table(tmp_path / "dask.parquet"), pq.read_table(tmp_path / "pool.parquet")
    assert got.num_rows == 60
    assert comparable(got) == comparable(want)


# --- the report

def test_the_report_ranks_sensitivities_and_its_worst_lines_reproduce_the_points(tmp_path):
    study_path = write_study(tmp_path, """
        profiles = ["step"]
        controllers = ["pid"]
        duration_s = 0.6
        [set]
        pid_speed_ki_a_per_rad = 5.5
        [parameters]
        pid_pos_kp_per_s = { values = [8.0, 15.0, 30.0, 60.0] }
        "reference.amplitude_rad" = { values = [0.5, 1.0] }
    """)
    out = tmp_path / "t.parquet"
    assert invoke("sweep", study_path, "--out", out, "--workers", 0).exit_code == 0  # in this process
    res = invoke("sweep", "report", out, "--out", tmp_path / "rep", "--worst", 2, "--json")
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert (tmp_path / "rep" / "t.html").is_file() and all(os.path.isfile(p) for p in rep["figures"])
    (group,) = rep["groups"]
    assert group["points"] == 8
    assert group["sensitivity"]["rise_time_s"]["pid_pos_kp_per_s"] < -0.8  # a stiffer loop rises faster
    rows = {r["point_id"]: r for r in pq.read_table(out).to_pylist()}
    assert group["limits"]["settling_time_s"]["pass_rate"] == \
        sum(r["pass.settling_time_s"] for r in rows.values()) / 8
    assert len(rep["worst"]) == 2 * len(group["limits"])
    assert any("_points/" in w["command"] for w in rep["worst"])  # a changed amplitude: a profile file
    for w in rep["worst"]:
        argv = shlex.split(w["command"])
        assert argv[:2] == ["bench", "sim"] and "pid_speed_ki_a_per_rad=5.5" in argv  # the fixed values too
        again = json.loads(invoke(*argv[1:], "--json").stdout)
        assert again["metrics"][w["limit"]] == w["value"] == rows[w["point_id"]][f"metric.{w['limit']}"]


def test_sweep_on_a_scheduler_from_the_cli_and_a_bad_address(tmp_path, cluster):
    study_path = write_study(tmp_path, SMALL)
    res = invoke("sweep", study_path, "--out", tmp_path / "d.parquet", "--scheduler", cluster.scheduler_address, "--json")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["executor"].startswith("dask") and s["rows"] == 12
    res = invoke("sweep", study_path, "--out", tmp_path / "e.parquet", "--scheduler", "127.0.0.1:8786")
    assert res.exit_code == 2 and "tcp://HOST:PORT" in res.stderr and not (tmp_path / "e.parquet").exists()


def _sweep_until_a_part_is_written(study_path, out):
    """A sweep in a process of its own, returned once it has written its first part file."""
    import subprocess
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-m", "bench", "sweep", str(study_path), "--out", str(out), "--workers", "1"],
                            start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while not list(table.parts_dir(out).glob("part-*.parquet")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the study ended before a part was written: make it longer"
    return proc


# 160 points of 8 s: several seconds on one worker, so that it is still running when its first part is written
LONG = SMALL.replace("points = 6", "points = 80").replace("duration_s = 0.3", "duration_s = 8.0")


@pytest.mark.parametrize("how", ["ctrl-c", "sigterm"])
def test_an_interrupted_study_keeps_the_finished_points_and_resume_runs_the_rest(tmp_path, how):
    study_path = write_study(tmp_path, LONG)
    out = tmp_path / "t.parquet"
    proc = _sweep_until_a_part_is_written(study_path, out)
    if how == "ctrl-c":
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the foreground process group: sweep and workers
    else:
        proc.terminate()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 3, err
    assert "--resume" in err and "Traceback" not in err
    kept = pq.read_table(out).num_rows
    assert 0 < kept < 160 and not table.parts_dir(out).exists()
    s = json.loads(invoke("sweep", study_path, "--out", out, "--resume", "--json").stdout)
    assert (s["skipped"], s["done"], s["rows"]) == (kept, 160 - kept, 160)


def test_a_killed_sweep_leaves_no_worker_behind_and_its_parts_resume(tmp_path):
    import time

    study_path = write_study(tmp_path, LONG)
    out = tmp_path / "t.parquet"
    proc = _sweep_until_a_part_is_written(study_path, out)
    children = [int(c) for c in open(f"/proc/{proc.pid}/task/{proc.pid}/children").read().split()]
    assert children
    proc.kill()
    proc.communicate(timeout=60)
    deadline = time.monotonic() + 30
    while any(os.path.exists(f"/proc/{c}") and open(f"/proc/{c}/stat").read().split()[2] != "Z" for c in children):
        assert time.monotonic() < deadline, "pool workers outlived a killed sweep"
        time.sleep(0.05)
    assert not out.exists() and list(table.parts_dir(out).glob("part-*.parquet"))
    parts = table.read(out).num_rows
    s = json.loads(invoke("sweep", study_path, "--out", out, "--resume", "--json").stdout)
    assert s["skipped"] == parts and s["rows"] == 160


STUDIES = sorted((Path(__file__).resolve().parent.parent / "studies").glob("*.toml"))


@pytest.mark.parametrize("path", STUDIES, ids=lambda p: p.name)
def test_every_shipped_study_is_valid(path):
    study = model.load(path)
    if study.tune:
        from bench.study.tunespec import parse

        assert parse(study).trials >= 1
    else:
        assert plan.points(study)  # every point checked against today's parameter ranges
