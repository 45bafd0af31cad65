"""Simulated seconds per wall second of `bench sim` (its own ``wall_time_s``), side by side.

For both controllers, in one run: the default integrator (long RK4 steps between gear contact
changes, ``plant.advance_period``) beside every period in ``substeps`` steps (``fixed_step``), each
with the wall and the CPU time of the simulation (the CPU time is what a loaded machine does not
blur); best of ``--repeat``, after the one-time kernel load (reported apart). ``--baseline DIR``
times the same runs with the code in DIR (``git archive COMMIT | tar -x -C DIR``) in a subprocess,
interleaved with ours, and prints ours / baseline.

    python benchmarks/sim_speed.py [--duration 60] [--repeat 5] [--baseline DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONTROLLERS = ("pid", "cnftsmc")


def measure(duration_s: float, repeat: int, fixed_step: bool) -> dict[str, tuple[float, float]]:
    """controller -> (best wall s, best CPU s) of ``run_profile``'s simulation, as `bench sim` times it."""
    import inspect

    from bench.simrun import log_every_for, run_profile, scenario_for
    from profiles import model
    from sim_backend import engine
    from sim_backend.params import SimParams

    prof = model.load("step").with_duration(duration_s)
    params = SimParams()
    out = {}
    for controller in CONTROLLERS:
        walls, cpus = [], []
        for _ in range(repeat):
            if not fixed_step:  # bench sim itself: its own wall_time_s
                c0 = time.thread_time()
                outcome = run_profile(prof, params, controller)
                walls.append(outcome.wall_time_s)
                cpus.append(time.thread_time() - c0)  # includes the metrics: an upper bound
                continue
            if "fixed_step" not in inspect.signature(engine.Simulation).parameters:
                raise SystemExit("this code has no fixed_step: time its default only")
            sim = engine.Simulation(params, controller, scenario_for(prof), log_every=log_every_for(params, 1000.0),
                                    fixed_step=True)
            w0, c0 = time.perf_counter(), time.thread_time()
            sim.run(duration_s)
            walls.append(time.perf_counter() - w0)
            cpus.append(time.thread_time() - c0)
        out[controller] = (min(walls), min(cpus))
    return out


def sim_cpu(duration_s: float, repeat: int) -> dict[str, float]:
    """controller -> best CPU s of the simulation alone (no metrics), at the default integrator."""
    from bench.simrun import log_every_for, scenario_for
    from profiles import model
    from sim_backend.engine import Simulation
    from sim_backend.params import SimParams

    prof = model.load("step").with_duration(duration_s)
    params = SimParams()
    out = {}
    for controller in CONTROLLERS:
        best = float("inf")
        for _ in range(repeat):
            sim = Simulation(params, controller, scenario_for(prof), log_every=log_every_for(params, 1000.0))
            c0 = time.thread_time()
            sim.run(duration_s)
            best = min(best, time.thread_time() - c0)
        out[controller] = best
    return out


def child(args: argparse.Namespace) -> None:
    """One tree's measurement as JSON on stdout (run with that tree first on the path)."""
    start = time.perf_counter()
    from bench.simrun import scenario_for
    from profiles import model
    from sim_backend.engine import Simulation
    from sim_backend.params import SimParams

    Simulation(SimParams(), "pid", scenario_for(model.load("step")))
    load_s = time.perf_counter() - start
    default = measure(args.duration, args.repeat, fixed_step=False)
    cpu = sim_cpu(args.duration, args.repeat)
    try:
        fixed = measure(args.duration, args.repeat, fixed_step=True)
    except SystemExit:
        fixed = None
    print(json.dumps({"load_s": load_s, "default": default, "cpu": cpu, "fixed": fixed}))


def run_tree(tree: Path, args: argparse.Namespace) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), RERUN_ANALYTICS="0")
    cmd = [sys.executable, str(ROOT / "benchmarks" / "sim_speed.py"), "--child", "--duration", str(args.duration),
           "--repeat", str(args.repeat)]
    proc = subprocess.run(cmd, env=env, cwd=tree, capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--baseline", type=Path, default=None, help="a checkout of the code to compare against")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    trees = {"ours": ROOT}
    if args.baseline is not None:
        trees["baseline"] = args.baseline.resolve()
    results: dict[str, dict] = {}
    for _ in range(2):  # interleaved: each tree's best of the two rounds
        for name, tree in trees.items():
            r = run_tree(tree, args)
            if name not in results:
                results[name] = r
                continue
            for key in ("default", "fixed"):
                if r[key] is not None:
                    for c in CONTROLLERS:
                        results[name][key][c] = [min(a, b) for a, b in zip(results[name][key][c], r[key][c])]
            for c in CONTROLLERS:
                results[name]["cpu"][c] = min(results[name]["cpu"][c], r["cpu"][c])
    d = args.duration
    print(f"`bench sim step --duration {d:g}`, best of {2 * args.repeat}; sim s / wall s (sim s / CPU s)")
    for name, r in results.items():
        print(f"{name}: kernel load {r['load_s']:.2f} s")
    header = f"{'controller':10} {'tree':9} {'bench sim (wall_time_s)':>24} {'CPU, simulation only':>21} {'fixed 20 µs steps':>18}"
    print(header)
    for c in CONTROLLERS:
        for name, r in results.items():
            wall, _ = r["default"][c]
            fixed = f"{d / r['fixed'][c][0]:8.0f}x ({d / r['fixed'][c][1]:.0f}x)" if r["fixed"] else "-"
            print(f"{c:10} {name:9} {d / wall:23.0f}x {d / r['cpu'][c]:20.0f}x {fixed:>18}")
        if "baseline" in results:
            ours, base = results["ours"]["default"][c][0], results["baseline"]["default"][c][0]
            ocpu, bcpu = results["ours"]["cpu"][c], results["baseline"]["cpu"][c]
            print(f"{c:10} {'ours/base':9} {base / ours:23.2f}x {bcpu / ocpu:20.2f}x")


if __name__ == "__main__":
    main()
