"""What an installed asammdf costs every process that loads the protocol, side by side.

    python benchmarks/import_cost.py [--repeat 5]

python-can imports asammdf (and with it pandas) when ``can`` is imported, if asammdf is installed
(``can/io/mf4.py``), and cantools imports ``can``: so every ``bench`` command pays for it, not only
``bench export --format mf4``. Prints the median wall time of ``import drivers.catalogue`` and of
``bench --help``, each in a fresh interpreter, with asammdf importable and with it hidden.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

HIDE = "import sys; sys.modules['asammdf'] = None; "  # what python-can sees when asammdf is not installed
CASES = {
    "import drivers.catalogue": "import drivers.catalogue",
    "bench --help": "import sys, runpy; sys.argv = ['bench', '--help']; runpy.run_module('bench', run_name='__main__')",
}


def wall_s(code: str) -> float:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    try:
        import asammdf  # noqa: F401
    except ImportError:
        sys.exit("asammdf is not installed: nothing to compare")
    print(f"{'':28s} {'with asammdf':>14s} {'hidden':>10s} {'ratio':>7s}   (median of {args.repeat}, s)")
    for label, code in CASES.items():
        samples = {name: [] for name in ("with", "hidden")}
        for _ in range(args.repeat):  # interleaved, so that a change in the machine's load hits both alike
            samples["with"].append(wall_s(code))
            samples["hidden"].append(wall_s(HIDE + code))
        with_s, hidden_s = (statistics.median(samples[k]) for k in ("with", "hidden"))
        print(f"{label:28s} {with_s:14.2f} {hidden_s:10.2f} {with_s / hidden_s:7.1f}")


if __name__ == "__main__":
    main()
