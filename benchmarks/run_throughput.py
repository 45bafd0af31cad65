"""Long ``bench run`` throughput, this tree beside another: the marginal speed with less of the start-up's noise.

    python benchmarks/run_throughput.py --against DIR [--duration 30] [--repeat 8] [--burners 2]

``run_speed.py``'s marginal speed (a 12 s run less a 2 s run) is the difference of two whole processes' walls,
each with about 0.4 s of start-up and end whose noise is as large as the 10 s of difference: on this machine
its ratio between two trees moved from 0.9 to 1.3 between runs of nine. Here each repeat runs one long ``bench
run step --fast`` (devices in their own process, the default) of this tree and of ``--against`` (another
checkout, e.g. ``git archive BASE | tar -x -C DIR``), in alternating order, with ``--burners`` busy processes
beside; printed: the medians of the whole process's wall and of the run's own ``wall_time_s`` (connect to
safe), the simulated seconds per second of the latter, every repeat's, and the ratio of the two trees.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def one(tree: Path, duration_s: float) -> tuple[float, float]:
    """Whole-process wall and the run's own wall_time_s of one ``bench run step --fast``."""
    env = {**os.environ, "PYTHONPATH": str(tree), "RERUN_ANALYTICS": "0",
           "EMA_BENCH_RUN_TELEMETRY_TIMEOUT_S": "2"}  # speed, not the monitors: a loaded machine must not end it
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        out = subprocess.run([sys.executable, "-m", "bench", "run", "step", "--duration", str(duration_s), "--fast",
                              "--json", "--output-dir", tmp], capture_output=True, text=True, env=env, cwd=tmp,
                             check=False)  # a run that fails says so in its JSON
        wall = time.perf_counter() - t
    result = json.loads(out.stdout)
    if result["end_cause"] != "complete":
        raise SystemExit(f"{tree}: the run ended {result['end_cause']} ({result['detail']})")
    return wall, result["wall_time_s"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", type=Path, required=True, help="another source tree, run beside this one")
    ap.add_argument("--duration", type=float, default=30.0, help="simulated seconds of each run")
    ap.add_argument("--repeat", type=int, default=8)
    ap.add_argument("--burners", type=int, default=2, help="busy processes beside")
    args = ap.parse_args()
    trees = {"this": ROOT, "against": args.against.resolve()}
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.burners)]
    runs: dict[str, list[tuple[float, float]]] = {name: [] for name in trees}
    load0 = os.getloadavg()[0]
    try:
        for r in range(args.repeat):
            order = list(trees.items()) if r % 2 == 0 else list(trees.items())[::-1]
            for name, tree in order:
                runs[name].append(one(tree, args.duration))
    finally:
        for proc in burners:
            proc.kill()
            proc.wait()
    print(f"bench run step --duration {args.duration:g} --fast, {args.burners} busy processes beside (load average"
          f" {load0:.1f} -> {os.getloadavg()[0]:.1f}), median of {args.repeat}:")
    speed = {}
    for name, got in runs.items():
        wall = statistics.median(w for w, _ in got)
        run = statistics.median(r for _, r in got)
        speed[name] = args.duration / run
        print(f"  {name:8s} whole {wall:6.2f} s  run {run:6.3f} s = {speed[name]:5.1f}x real time"
              f"  (each: {' '.join(f'{args.duration / r:.1f}' for _, r in got)})")
    print(f"  this / against: {speed['this'] / speed['against']:.2f}")


if __name__ == "__main__":
    main()
