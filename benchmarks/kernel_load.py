"""What loading the simulation's kernel costs a fresh process, piece by piece, and what numba loads from its cache.

Each repeat is a fresh interpreter that does what the devices' process of ``bench run`` does before it says
``ready``, timing in turn: the CLI's import with numpy's, numba's import, the kernel's modules, numba's CPU
target set-up (the first ``refresh`` of its target context, which the first cache load would do), and the
kernel from numba's on-disk cache; and counting, on numba's cache class, the overloads asked of the cache, those
found, the cache indexes read and the overloads compiled and saved instead (0 on a warm cache). Prints the
medians, each process's CPU time, and with ``--untrimmed`` the same beside it without bench/numba_trim.py.

    python benchmarks/kernel_load.py [--repeat 5] [--untrimmed]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

CHILD = r'''
import json, sys, time
t0 = time.perf_counter()
counts = {"asked": 0, "found": 0, "indexes": 0, "compiled": 0}
from numba_counting import count_cache  # installed before numba is imported
count_cache(counts)
if sys.argv[1] == "untrimmed":
    from bench import blas_probe
    blas_probe.install()
    import click, bench.errors  # what bench.cli imports beside the probes
else:
    import bench.cli  # installs bench/blas_probe.py and bench/numba_trim.py
import numpy as np
t1 = time.perf_counter()
import numba
t2 = time.perf_counter()
from profiles import waveforms
from sim_backend.engine import Scenario, Simulation
from sim_backend.params import SimParams
t3 = time.perf_counter()
from numba.core.registry import cpu_target
cpu_target.target_context.refresh()
t4 = time.perf_counter()
Simulation(SimParams(), "pid", Scenario(0, np.zeros(waveforms.MAX_PARAMS)))  # as sim_backend/virtual_ema.py does
t5 = time.perf_counter()
print(json.dumps({"the CLI and numpy": t1 - t0, "numba's import": t2 - t1, "the kernel's modules": t3 - t2,
                  "numba's target set-up": t4 - t3, "the kernel from the cache": t5 - t4,
                  "CPU": time.process_time(), **counts}))
'''

COUNTING = r'''
import importlib.abc, importlib.util, sys

def count_cache(counts):
    """Wrap numba.core.caching.Cache's load and save, and the index read, when that module is imported."""
    class Finder(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name != "numba.core.caching":
                return None
            sys.meta_path.remove(self)
            spec = importlib.util.find_spec(name)
            exec_module = spec.loader.exec_module
            def wrapped(module):
                exec_module(module)
                load, save, index = (module.Cache.load_overload, module.Cache.save_overload,
                                     module.IndexDataCacheFile._load_index)
                def load_overload(self, sig, target_context):
                    found = load(self, sig, target_context)
                    counts["asked"] += 1
                    counts["found"] += found is not None
                    return found
                def save_overload(self, sig, data):
                    counts["compiled"] += 1
                    return save(self, sig, data)
                def load_index(self):
                    counts["indexes"] += 1
                    return index(self)
                module.Cache.load_overload, module.Cache.save_overload = load_overload, save_overload
                module.IndexDataCacheFile._load_index = load_index
            spec.loader.exec_module = wrapped
            return spec
    sys.meta_path.insert(0, Finder())
'''


def one(mode: str, helper_dir: str) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([helper_dir, str(ROOT)])}
    out = subprocess.run([sys.executable, "-c", CHILD, mode], env=env, capture_output=True, text=True, check=True,
                         cwd=helper_dir)
    return json.loads(out.stdout.splitlines()[-1])


def main() -> None:
    import tempfile

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--untrimmed", action="store_true", help="also without bench/numba_trim.py, interleaved")
    args = parser.parse_args()
    modes = ["trimmed", "untrimmed"] if args.untrimmed else ["trimmed"]
    runs: dict[str, list[dict]] = {m: [] for m in modes}
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as helper_dir:
        Path(helper_dir, "numba_counting.py").write_text(COUNTING)
        one(modes[0], helper_dir)  # a cold cache compiles here, once, and is not counted
        for _ in range(args.repeat):
            for mode in modes:
                runs[mode].append(one(mode, helper_dir))
    print(f"a fresh process loading the kernel: median of {args.repeat}, s (load average {load:.1f} ->"
          f" {os.getloadavg()[0]:.1f})")
    keys = list(runs[modes[0]][0])
    print(f"  {'':28s}" + "".join(f"{m:>12s}" for m in modes))
    for key in keys:
        values = [statistics.median(r[key] for r in runs[m]) for m in modes]
        counted = key in ("asked", "found", "indexes", "compiled")
        label = {"asked": "overloads asked of the cache", "found": "found in it", "indexes": "cache indexes read",
                 "compiled": "compiled (cache misses)"}.get(key, key)
        print(f"  {label:28s}" + "".join(f"{v:12.0f}" if counted else f"{v:12.3f}" for v in values))


if __name__ == "__main__":
    main()
