"""What starting a ``bench`` command costs, side by side: this tree against another, and asammdf installed or hidden.

    python benchmarks/import_cost.py [--repeat 5] [--against DIR] [--asammdf]

Each case runs in a fresh interpreter (this one's executable, not a launcher script), and the median
wall time of ``--repeat`` runs is printed, interleaved so that a change in the machine's load hits
every column alike:
- start-up: ``python -c pass`` (the floor), ``import bench.cli``, ``bench --help``, ``bench run --help``,
  ``bench sim --help``, and ``bench run step --duration 0.01`` (a whole run, the devices started and
  stopped: its start-up and ending); with ``--against DIR`` (a checkout of other code, e.g. exported by
  ``git archive BASE | tar -x -C DIR``) the same commands on that code beside, and the ratio;
- ``--asammdf``: python-can imports asammdf (and with it pandas) when ``can`` is imported, if asammdf is
  installed (``can/io/mf4.py``), and cantools imports ``can``: ``import drivers.catalogue`` and
  ``bench --help`` with asammdf importable and with it hidden.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HIDE = "import sys; sys.modules['asammdf'] = None; "  # what python-can sees when asammdf is not installed
BENCH = "import sys, runpy; sys.argv = ['bench', {args}]; runpy.run_module('bench', run_name='__main__')"
STARTUP = {
    "python -c pass": "pass",
    "import bench.cli": "import bench.cli",
    "bench --help": BENCH.format(args="'--help'"),
    "bench run --help": BENCH.format(args="'run', '--help'"),
    "bench sim --help": BENCH.format(args="'sim', '--help'"),
    "bench run step --duration 0.01": BENCH.format(args="'run', 'step', '--duration', '0.01', '--json'"),
}
ASAMMDF = {"import drivers.catalogue": "import drivers.catalogue", "bench --help": BENCH.format(args="'--help'")}


def wall_s(code: str, tree: Path, cwd: str) -> float:
    env = {**os.environ, "PYTHONPATH": str(tree), "RERUN_ANALYTICS": "0", "EMA_BENCH_RUN_OUTPUT_DIR": cwd}
    t = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", code], stdout=subprocess.DEVNULL, env=env, cwd=cwd)
    if done.returncode not in (0, 1):  # 1: the 10 ms run's limits fail, as they should
        raise RuntimeError(f"exit {done.returncode}: {code}")
    return time.perf_counter() - t


def table(title: str, cases: dict[str, str], columns: dict[str, tuple[Path, str]], repeat: int) -> None:
    """``columns``: label -> (source tree, code prefix)."""
    names = list(columns)
    header = "".join(f"{n:>14s}" for n in names)
    ratio = f"{names[0] + ' / ' + names[1]:>22s}" if len(names) == 2 else ""
    print(f"{title:34s}{header}{ratio}   (median of {repeat}, s)")
    with tempfile.TemporaryDirectory() as tmp:
        for label, code in cases.items():
            samples = {n: [] for n in names}
            for _ in range(repeat):
                for n in names:
                    tree, prefix = columns[n]
                    samples[n].append(wall_s(prefix + code, tree, tmp))
            medians = [statistics.median(samples[n]) for n in names]
            row = "".join(f"{m:14.3f}" for m in medians)
            print(f"{label:34s}{row}" + (f"{medians[0] / medians[1]:22.2f}" if len(names) == 2 else ""), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--against", type=Path, default=None, help="another source tree to compare with")
    parser.add_argument("--asammdf", action="store_true", help="also asammdf importable against hidden")
    args = parser.parse_args()
    columns = {"this tree": (ROOT, "")}
    if args.against is not None:
        columns["against"] = (args.against.resolve(), "")
    for tree, _ in columns.values():  # each tree's kernels compiled and cached, its files in the page cache
        wall_s(STARTUP["bench run step --duration 0.01"], tree, tempfile.gettempdir())
    table("start-up", STARTUP, columns, args.repeat)
    if args.asammdf:
        try:
            import asammdf  # noqa: F401
        except ImportError:
            sys.exit("asammdf is not installed: nothing to compare")
        table("asammdf", ASAMMDF, {"with asammdf": (ROOT, ""), "hidden": (ROOT, HIDE)}, args.repeat)


if __name__ == "__main__":
    main()
