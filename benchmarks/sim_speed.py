"""Simulated seconds per wall second of the simulation core (`bench sim` without the CLI).

Prints, side by side in one run, the real-time factor of both controllers at the default
integration step and at half of it, after the one-time kernel load (which is reported apart).

    python benchmarks/sim_speed.py [--duration 10] [--repeat 5]
"""

from __future__ import annotations

import argparse
import time

from bench.simrun import scenario_for
from profiles import model
from sim_backend.engine import Simulation
from sim_backend.params import SimParams


def best_wall_time(params: SimParams, controller: str, duration_s: float, repeat: int) -> float:
    prof = model.load("step")
    best = float("inf")
    for _ in range(repeat):
        sim = Simulation(params, controller, scenario_for(prof))
        start = time.perf_counter()
        sim.run(duration_s)
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    start = time.perf_counter()
    Simulation(SimParams(), "pid", scenario_for(model.load("step")))
    print(f"kernel load (cached compile): {time.perf_counter() - start:.3f} s")
    print(f"{'controller':10} {'step':>8} {'wall s':>8} {'sim s / wall s':>15}")
    for controller in ("pid", "cnftsmc"):
        for substeps in (5, 10):
            params = SimParams(substeps=substeps)
            wall = best_wall_time(params, controller, args.duration, args.repeat)
            step_us = 1e6 / (params.current_loop_hz * substeps)
            print(f"{controller:10} {step_us:6.1f}µs {wall:8.4f} {args.duration / wall:15.1f}")


if __name__ == "__main__":
    main()
