"""Peak resident memory of the commands that read a run's log, on logs of two lengths, for this tree
and (optionally) another one side by side: docs/RELIABILITY.md, "Reading a long log: memory".

    python benchmarks/log_memory.py                          # makes 60 s and 600 s step logs first
    python benchmarks/log_memory.py --logs A.mcap B.mcap --other /work/main

Each command runs as ``python -m bench ...`` under ``/usr/bin/time -f %M`` with the tree first on
PYTHONPATH; the figure is the kernel's peak resident set of that process, in MB.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
COMMANDS = {
    "inspect": ["inspect", "{log}", "--json"],
    "report": ["report", "{log}", "--out", "{out}", "--json"],
    "compare": ["compare", "{log}", "{log}", "--out", "{out}", "--json"],
    "csv": ["export", "{log}", "--format", "csv", "-o", "{out}/x.csv"],
}


def _env(tree: Path) -> dict:
    return {**os.environ, "PYTHONPATH": str(tree), "RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg",
            "EMA_BENCH_RUN_TELEMETRY_TIMEOUT_S": "2.0"}  # a loaded machine must not cut the log short


def make_log(duration_s: float, folder: Path) -> str:
    res = subprocess.run([sys.executable, "-m", "bench", "run", "step", "--duration", f"{duration_s:g}", "--fast",
                          "--output-dir", str(folder), "--json"], env=_env(HERE), capture_output=True, text=True,
                         cwd=HERE)
    if res.returncode not in (0, 1):
        raise SystemExit(f"the {duration_s:g} s run failed: {res.stderr.strip()}")
    return json.loads(res.stdout)["mcap"]


def peak_mb(tree: Path, args: list[str]) -> float:
    with tempfile.TemporaryDirectory() as out, tempfile.NamedTemporaryFile("r") as stats:
        argv = [a.replace("{out}", out) for a in args]
        res = subprocess.run(["/usr/bin/time", "-f", "%M", "-o", stats.name, sys.executable, "-m", "bench", *argv],
                             env=_env(tree), capture_output=True, text=True, cwd=tree)
        if res.returncode not in (0, 1):
            raise SystemExit(f"{' '.join(argv)} failed in {tree}: {res.stderr.strip()[-300:]}")
        return int(stats.read().split()[-1]) / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", nargs=2, metavar="MCAP", help="a short and a long log (default: made here)")
    ap.add_argument("--durations", nargs=2, type=float, default=(60.0, 600.0), metavar="S")
    ap.add_argument("--other", type=Path, help="another tree to measure beside this one (e.g. main before a change)")
    opts = ap.parse_args()
    with tempfile.TemporaryDirectory() as runs:
        logs = opts.logs or [make_log(d, Path(runs) / f"{d:g}") for d in opts.durations]
        trees = [HERE] + ([opts.other.resolve()] if opts.other else [])
        head = ["command", "log"] + [str(t) for t in trees] + (["this / other"] if opts.other else [])
        print(" | ".join(head))
        for name, args in COMMANDS.items():
            for log in logs:
                mb = [peak_mb(t, [a.replace("{log}", log) for a in args]) for t in trees]
                ratio = [f"{mb[0] / mb[1]:.2f}"] if opts.other else []
                print(" | ".join([name, Path(log).name] + [f"{m:.0f} MB" for m in mb] + ratio), flush=True)


if __name__ == "__main__":
    main()
