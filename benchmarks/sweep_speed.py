"""Points per second and simulated seconds per wall second of ``bench sweep``, by executor, side by side.

Times one study (default studies/plant_drift_mc.toml: 200 points of 10 s) on a process pool of 1 and 2
workers and on a Dask LocalCluster of 2 and 4 worker processes (1 thread each), metrics and Parquet table
included, with the workers already started and their kernels loaded (start-up is reported apart); then
where a point's time goes, in this process.

    python benchmarks/sweep_speed.py [--study FILE] [--repeat 2]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from bench.simrun import judge, log_every_for, metrics_for, scenario_for
from bench.study import executors, model, plan, worker
from bench.study.sweep import job_for, run_sweep
from bench.study.table import TableWriter, schema_for
from sim_backend.engine import Simulation
from sim_backend.params import SimParams

ROOT = Path(__file__).resolve().parent.parent
TABLE_ROWS, TABLE_PART = 2000, 50  # a part is what 2 s of a study on two cores finishes (about 50 points of 10 s)


def cpu_s() -> float:
    """CPU seconds used so far by this process and every live child (pool workers, a LocalCluster's workers)."""
    import psutil

    procs = [psutil.Process()] + psutil.Process().children(recursive=True)
    total = 0.0
    for p in procs:
        try:
            t = p.cpu_times()
            total += t.user + t.system
        except psutil.NoSuchProcess:
            pass
    return total


def timed_sweep(study, executor, folder: Path, repeat: int) -> tuple[float, float, int, float, float]:
    """(start-up s, best wall s, points, simulated s, CPU s of that run) with the executor opened once.

    On a machine others share, the wall time says what the study got; the CPU time says what it cost.
    """
    start = time.perf_counter()
    with executor:
        warm = model.load(study.path)
        warm_pts = plan.points(warm)[: 2 * max(executor.workers, 1)]
        list(executor.run(job_for(warm), executors.batches(warm_pts, 1)))  # spawn workers, load kernels
        startup = time.perf_counter() - start
        best, best_cpu = None, None
        for i in range(repeat):
            c0 = cpu_s()
            t = run_sweep(study, folder / f"t{i}.parquet", executor, force=True)
            used = cpu_s() - c0
            if best is None or t.elapsed_s < best.elapsed_s:
                best, best_cpu = t, used
    return startup, best.elapsed_s, best.done, best.sim_s, best_cpu


def breakdown(study, n: int) -> dict[str, float]:
    """Mean seconds per point of each step of a worker's run_point, measured in this process."""
    pts = plan.points(study)[:n]
    job = job_for(study)
    worker.warm_up()
    parts = {"parameters and profile": 0.0, "simulation set-up (checks, DSP view)": 0.0, "simulation (kernel)": 0.0,
             "metrics and verdicts": 0.0}
    for p in pts:
        t0 = time.perf_counter()
        params = SimParams().with_overrides({**job.fixed, **p.sim_values})
        prof = model.with_fields(job.profiles[p.profile], p.field_values)
        t1 = time.perf_counter()
        sim = Simulation(params, p.controller, scenario_for(prof), log_every=log_every_for(params, job.sample_rate_hz))
        t2 = time.perf_counter()
        result = sim.run(prof.duration_s)
        t3 = time.perf_counter()
        metrics = metrics_for(prof, result)
        judge(metrics, prof.limits)
        t4 = time.perf_counter()
        parts["parameters and profile"] += t1 - t0
        parts["simulation set-up (checks, DSP view)"] += t2 - t1
        parts["simulation (kernel)"] += t3 - t2
        parts["metrics and verdicts"] += t4 - t3
    start = time.perf_counter()
    rows = [worker.run_point(job, p) for p in pts]
    whole = (time.perf_counter() - start) / n
    # the table as a study writes it: parts of TABLE_PART rows, then one merge, here for TABLE_ROWS rows
    many = [{**r, "point_id": f"{i:06d}/{r['point_id']}"} for i in range(TABLE_ROWS // n) for r in rows]
    best = float("inf")
    for _ in range(3):
        with tempfile.TemporaryDirectory() as tmp:
            w = TableWriter(Path(tmp) / "t.parquet", schema_for(study, "sweep"), resume=False, force=True)
            start = time.perf_counter()
            for i in range(0, len(many), TABLE_PART):
                w.add(many[i:i + TABLE_PART])
                w.flush()
            w.close()
            best = min(best, (time.perf_counter() - start) / len(many))
    parts["table (Parquet, per point)"] = best
    out = {k: v / n for k, v in parts.items() if k != "table (Parquet, per point)"}
    out["table (Parquet, per point)"] = parts["table (Parquet, per point)"]
    out["whole run_point"] = whole
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default=str(ROOT / "studies" / "plant_drift_mc.toml"))
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--no-dask", action="store_true")
    ap.add_argument("--breakdown-only", action="store_true", help="Only where a point's time goes.")
    args = ap.parse_args()
    study = model.load(args.study)
    print(f"study {study.name}: {len(plan.points(study))} points · {executors.cores()} cores · "
          f"load average {os.getloadavg()[0]:.2f} at start")
    print(f"{'executor':34} {'start-up s':>10} {'wall s':>8} {'points/s':>9} {'sim s/wall s':>13} {'vs 1':>6}"
          f" {'CPU s':>7} {'sim s/CPU s':>12} {'load':>5}")
    configs = [] if args.breakdown_only else [("pool, 1 worker", lambda: executors.PoolExecutor(1), 1),
                                              ("pool, 2 workers", lambda: executors.PoolExecutor(2), 2)]
    if not args.no_dask and not args.breakdown_only:
        configs += [(f"LocalCluster, {n} worker processes", n, n) for n in (2, 4)]
    base = None
    with tempfile.TemporaryDirectory() as tmp:
        for label, make, n in configs:
            cluster = None
            if isinstance(make, int):
                from distributed import LocalCluster

                cluster = LocalCluster(host="127.0.0.1", dashboard_address=None, n_workers=make,
                                       threads_per_worker=1, processes=True, silence_logs=40)
                executor = executors.DaskExecutor(cluster.scheduler_address)
            else:
                executor = make()
            try:
                startup, wall, done, sim_s, cpu = timed_sweep(study, executor, Path(tmp), args.repeat)
            finally:
                if cluster is not None:
                    cluster.close()
            rate = sim_s / wall
            base = base or rate
            print(f"{label:34} {startup:10.2f} {wall:8.2f} {done / wall:9.1f} {rate:13.0f} {rate / base:5.2f}x"
                  f" {cpu:7.2f} {sim_s / cpu:12.0f} {os.getloadavg()[0]:5.1f}")
    print(f"\nwhere a point's time goes (in this process, mean of 40 points; the table: best of 3 writes of"
          f" {TABLE_ROWS} rows in parts of {TABLE_PART}; load average {os.getloadavg()[0]:.2f}):")
    for k, v in breakdown(study, 40).items():
        print(f"  {k:38} {1e3 * v:8.2f} ms")


if __name__ == "__main__":
    main()
