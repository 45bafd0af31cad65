"""The runner's end-of-run metrics: peak memory and time, streamed over the spool against read whole.

    python benchmarks/run_metrics_memory.py [--samples 600000 3600000] [--kind multistep]

For each length, two fresh processes each fill a sample spool (bench/spool.py) with that many samples of a
lagging sine at 1 kHz (the hour soak's 3.6 million), then compute the run's metrics as the runner does now
(bench/metrics_stream.py `of_blocks`, blocks of the spool) or as it did before (the whole spool read into
columns, bench/metrics.py `compute`). Prints each one's resident memory before the metrics, its peak while
computing them (the kernel's VmHWM, reset once the spool is filled: /proc/self/clear_refs) and the metrics'
wall time, side by side.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time

PARAMS = {"sinusoid": {"amplitude_rad": 0.1, "frequency_hz": 2.0}, "step": {"amplitude_rad": 0.2, "start_s": 0.1},
          "multistep": {"amplitude_rad": 0.2}}


def _status_mb(field: str) -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(field + ":")) / 1024


def child(n: int, kind: str, how: str) -> dict:
    import numpy as np

    from bench import metrics_stream
    from bench.metrics import compute
    from bench.spool import ROW_BYTES, SampleSpool

    spool = SampleSpool()
    block = 100_000
    for start in range(0, n, block):  # rows as on_ema writes them, a block at a time (a Python sample each is slow)
        c = np.arange(start, min(n, start + block), dtype=float)
        t = c / 1000.0
        rows = np.zeros((c.size, ROW_BYTES // 8))
        rows[:, 0], rows[:, 1] = c, t
        rows[:, 3] = 0.1 * np.sin(4 * math.pi * t)
        rows[:, 2] = 0.095 * np.sin(4 * math.pi * t - 0.1)
        rows[:, 4] = 30 * rows[:, 2] + 0.03 * np.sin(40 * t)
        rows[:, 7] = rows[:, 8] = 5 * np.cos(4 * math.pi * t)
        rows[:, 12], rows[:, 13] = 20.0, 3.0
        spool._file.write(rows.tobytes())
    rows = spool.rows()
    with open("/proc/self/clear_refs", "w") as f:  # the high-water mark from here: the metrics', not the filling's
        f.write("5")
    before = _status_mb("VmRSS")
    t0 = time.perf_counter()
    if how == "streamed":
        metrics_stream.of_blocks(lambda: spool.blocks(rows), kind, PARAMS[kind], 30.0, 0.02, 1000.0)
    else:
        compute(spool.columns(rows), kind, PARAMS[kind], 30.0, 0.02, 1000.0)
    wall = time.perf_counter() - t0
    spool.close()
    return {"before_mb": before, "peak_mb": _status_mb("VmHWM"), "wall_s": wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, nargs="+", default=[600_000, 3_600_000])
    ap.add_argument("--kind", default="multistep", choices=sorted(PARAMS))
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(int(args.child[0]), args.child[1], args.child[2])))
        return
    print(f"{args.kind}, load average {os.getloadavg()[0]:.1f}")
    print(f"{'samples':>9} {'how':9} {'RSS before, MB':>15} {'peak, MB':>9} {'metrics, s':>11}")
    for n in args.samples:
        for how in ("whole", "streamed"):
            out = subprocess.run([sys.executable, __file__, "--child", str(n), args.kind, how], capture_output=True,
                                 text=True, check=True)
            r = json.loads(out.stdout)
            print(f"{n:9d} {how:9} {r['before_mb']:15.1f} {r['peak_mb']:9.1f} {r['wall_s']:11.2f}", flush=True)


if __name__ == "__main__":
    main()
