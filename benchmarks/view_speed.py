"""Seeing runs: a 10-minute 1 kHz run replayed to an .rrd, beside ``rerun mcap convert``; the live stream's cost.

    python benchmarks/view_speed.py [--minutes 10]

Prints, in one run:
- the wall time of ``bench replay RUN.mcap --rerun save:FILE.rrd`` on a run of ``--minutes`` (made
  first with ``bench run step``, as fast as possible), and of ``rerun mcap convert`` on the same file;
- the CPU the live stream adds to runs of 10 s and 30 s paced to real time (``--rerun save:``
  against ``off``): the difference of the two is the streaming's own cost per second, apart from
  its start-up.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ENV = {**os.environ, "RERUN_ANALYTICS": "0"}


def bench(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bench", *args], capture_output=True, text=True, env=ENV)


def timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, env=ENV)
    return time.perf_counter() - t0


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        res = bench("run", "step", "--duration", str(60 * args.minutes), "--json", "--output-dir", str(tmp))
        mcap = json.loads(res.stdout)["mcap"]
        size = os.path.getsize(mcap) / 2**20
        replay = min(timed([sys.executable, "-m", "bench", "replay", mcap, "--rerun", f"save:{tmp / f'r{i}.rrd'}"])
                     for i in range(2))
        convert = min(timed(["rerun", "mcap", "convert", mcap, "-o", str(tmp / f"c{i}.rrd")]) for i in range(2))
        print(f"{args.minutes:g}-minute run at 1 kHz ({size:.1f} MiB MCAP): bench replay to .rrd {replay:.2f} s,"
              f" rerun mcap convert {convert:.2f} s (ratio {replay / convert:.1f}x)")

        cpu = {}
        for seconds in (10, 30):
            for mode in ("off", f"save:{tmp / 'live.rrd'}"):
                before = children_cpu()
                res = bench("run", "step", "--duration", str(seconds), "--realtime", "--rerun", mode, "--json",
                            "--output-dir", str(tmp))
                assert json.loads(res.stdout)["end_cause"] == "complete", res.stderr
                cpu[seconds, mode.split(":")[0]] = children_cpu() - before
        extra10 = cpu[10, "save"] - cpu[10, "off"]
        extra30 = cpu[30, "save"] - cpu[30, "off"]
        per_s = (extra30 - extra10) / 20.0
        print(f"live stream at 1 kHz, paced to real time: the stream adds {extra10:.2f} s CPU to a 10 s run and"
              f" {extra30:.2f} s to a 30 s run; streaming itself: {per_s:.3f} s CPU per second = {100 * per_s:.1f} %"
              f" of one core, plus {extra10 - 10 * per_s:.2f} s to start (importing rerun, the blueprint)")


if __name__ == "__main__":
    main()
