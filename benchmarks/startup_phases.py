"""Where `bench run`'s start-up goes: a timeline of the bench's phases and of its devices' process.

Runs `python -m bench run PROFILE --duration S --json` (this checkout's code) with a `sitecustomize` on the
path that stamps, on one clock shared by every process (CLOCK_MONOTONIC), the interpreter's start, the
first import of the heavy packages and the start and end of the functions named in PHASES, in the bench,
its devices' process and its log writer. It prints one merged timeline per run, times from the command's
start, and a summary of the marks that bound the start-up (the devices' process started and ready, the run
begun and ended, the command's return) and of the CPU time (the bench's own process, and the whole command's:
every process it waited for), median of ``--repeat``; ``--against DIR`` runs another tree's code
(``git archive BASE | tar -x -C DIR``) interleaved with this one's.

    python benchmarks/startup_phases.py [--repeat 3] [--devices process|thread] [--duration 2] [--against DIR] [--quiet]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# module: the functions and methods whose start and end are stamped
PHASES = {
    "bench.cli.run": ["resolve_config", "run_parameters", "_describe_run", "git_commit", "_index", "_report"],
    "bench.device_process": ["DeviceProcess.__init__", "DeviceProcess.wait_ready", "DeviceProcess.stop",
                             "DeviceProcess.close"],
    "bench.devices": ["open_devices", "Devices.close"],
    "bench.recorder": ["Recorder.__init__", "Recorder.close"],
    "bench.runner": ["Runner.run", "Runner._connect", "Runner._check_envelope", "Runner._start", "Runner._monitor",
                     "Runner._stop_safely", "Runner._finish", "Runner._metrics"],
    "profiles.model": ["load"],
    "sim_backend.load_step": ["check_load_step"],
    "bench.cli.sim_device": ["_managed", "_handed_over"],
    "sim_backend.virtual_bench": ["VirtualBench.__init__", "VirtualBench.close"],
    "sim_backend.jit_cache": ["ensure_fresh"],
    "drivers.link": ["Link.close", "Link.release_heartbeat"],
    "drivers.device": ["DeviceClient.close"],
    "drivers.pty": ["PtyPort.close"],
    "bench.history": ["record_of", "Store.add", "Store.__init__"],
}
# packages whose first import is stamped (the audit hook's "import" event: the start of the import)
HEAVY = ["numpy", "numba", "scipy", "scipy.linalg", "cantools", "can", "mcap", "google.protobuf", "rich", "serial",
         "sim_backend.engine", "profiles.waveforms", "numba.np.arraymath", "bench.runner", "bench.recorder"]

SITECUSTOMIZE = r'''
import os, sys, time
_OUT = os.environ.get("BENCH_PHASES_OUT")
if _OUT:
    import importlib.abc, importlib.machinery
    _PID = os.getpid()
    def _stamp(what):
        # opened each time: a child forked from the bench (bench/device_process.py) has its descriptors closed
        fd = os.open(_OUT, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, f"{time.monotonic():.6f} {os.getpid()} {what}\n".encode())
        finally:
            os.close(fd)
    _stamp("interpreter " + " ".join(sys.argv[1:4] if len(sys.argv) > 1 else sys.orig_argv[1:5]))
    _PHASES = %(phases)r
    _HEAVY = set(%(heavy)r)
    _seen = set()
    def _audit(event, args):
        if event == "import" and args[0] in _HEAVY and args[0] not in _seen:
            _seen.add(args[0])
            _stamp("import " + args[0])
    sys.addaudithook(_audit)
    def _wrap(owner, name, label):
        import functools
        fn = owner.__dict__.get(name)
        if fn is None:  # not in this tree's code
            return
        @functools.wraps(fn)
        def wrapper(*a, **k):
            _stamp("begin " + label)
            try:
                return fn(*a, **k)
            finally:
                _stamp("end " + label)
        setattr(owner, name, wrapper)
    class _Finder(importlib.abc.MetaPathFinder):
        def find_spec(self, fullname, path, target=None):
            if fullname not in _PHASES:
                return None
            for finder in sys.meta_path:
                if finder is self or not hasattr(finder, "find_spec"):
                    continue
                spec = finder.find_spec(fullname, path, target)
                if spec is not None:
                    break
            else:
                return None
            loader = spec.loader
            exec_module = loader.exec_module
            def exec_and_wrap(module):
                exec_module(module)
                for item in _PHASES[fullname]:
                    owner, _, name = item.rpartition(".")
                    obj = getattr(module, owner, None) if owner else module
                    if obj is not None:
                        _wrap(obj, name, item)
            loader.exec_module = exec_and_wrap
            return spec
    sys.meta_path.insert(0, _Finder())
    import atexit
    atexit.register(lambda: _stamp(f"exit cpu_s {time.process_time():.4f}"))
'''


# the marks of the summary: (what, the first stamp that says it)
MARKS = (("devices started", "end DeviceProcess.__init__"), ("devices ready", "end DeviceProcess.wait_ready"),
         ("run begun", "begin Runner.run"), ("run ended", "end Runner.run"), ("returned", "command returned"))
# CPU seconds: the bench's own (its process, at exit) and the whole command's (every process it waited for)
CPU = (("bench CPU", "exit cpu_s "), ("all CPU", "command cpu_s "))


def one_run(args, trace_dir: str, out_dir: str, tree: Path = ROOT) -> list[tuple[float, int, str]]:
    stamps = Path(trace_dir) / "stamps.txt"
    stamps.unlink(missing_ok=True)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([trace_dir, str(tree)]), "BENCH_PHASES_OUT": str(stamps),
           "EMA_BENCH_BACKEND_DEVICES": args.devices, "RERUN_ANALYTICS": "0"}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "bench", "run", args.profile, "--duration", str(args.duration),
                           "--json", "--output-dir", out_dir], env=env, cwd=out_dir, capture_output=True, text=True)
    t1 = time.monotonic()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_s = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    if proc.returncode not in (0, 1):
        sys.exit(f"bench run failed ({proc.returncode}): {proc.stderr.strip()}")
    rows = []
    for line in stamps.read_text().splitlines():
        t, pid, what = line.split(" ", 2)
        rows.append((float(t) - t0, int(pid), what))
    rows.append((t1 - t0, 0, "command returned"))
    rows.append((t1 - t0, 0, f"command cpu_s {cpu_s:.4f}"))
    return sorted(rows)


def show(rows) -> None:
    pids = []
    for _, pid, _ in rows:
        if pid and pid not in pids:
            pids.append(pid)
    names = {pid: ("bench", "devices", "writer", "other")[min(i, 3)] for i, pid in enumerate(pids)}
    begun: dict[tuple[int, str], float] = {}
    for t, pid, what in rows:
        who = names.get(pid, "")
        kind, _, label = what.partition(" ")
        if kind == "begin":
            begun[(pid, label)] = t
            continue
        extra = f"  ({t - begun.pop((pid, label)):.3f} s)" if kind == "end" and (pid, label) in begun else ""
        print(f"{t:7.3f}  {who:8s} {what}{extra}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default="step")
    parser.add_argument("--duration", type=float, default=2.0)
    parser.add_argument("--devices", choices=["process", "thread"], default="process")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--against", type=Path, default=None, help="another source tree, run beside this one")
    parser.add_argument("--quiet", action="store_true", help="the summary only, not each run's timeline")
    args = parser.parse_args()
    trees = {"this": ROOT, **({"against": args.against.resolve()} if args.against is not None else {})}
    marks: dict[str, dict[str, list[float]]] = {name: {m: [] for m, _ in MARKS + CPU} for name in trees}
    loads = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as trace_dir, tempfile.TemporaryDirectory() as out_dir:
        Path(trace_dir, "sitecustomize.py").write_text(SITECUSTOMIZE % {"phases": PHASES, "heavy": HEAVY})
        for i in range(args.repeat):
            for name, tree in trees.items():
                rows = one_run(args, trace_dir, out_dir, tree)
                for mark, stamp in MARKS:
                    t = next((t for t, _, what in rows if what == stamp), None)
                    if t is not None:
                        marks[name][mark].append(t)
                bench_pid = rows[0][1]  # the first stamp is the bench's interpreter's
                for mark, prefix in CPU:
                    marks[name][mark] += [float(what[len(prefix):]) for _, pid, what in rows
                                          if what.startswith(prefix) and pid in (bench_pid, 0)][:1]
                if not args.quiet:
                    print(f"== {name}, run {i + 1}: bench run {args.profile} --duration {args.duration:g} --json,"
                          f" devices {args.devices}, load average {os.getloadavg()[0]:.2f}")
                    show(rows)
        loads.append(os.getloadavg()[0])
    print(f"bench run {args.profile} --duration {args.duration:g} --json, devices {args.devices}: median of"
          f" {args.repeat}: marks in s from the command's start, CPU in s (load average {loads[0]:.1f} -> {loads[1]:.1f})")
    print(f"  {'tree':8s}" + "".join(f"{m:>16s}" for m, _ in MARKS + CPU))
    for name in trees:
        print(f"  {name:8s}" + "".join(f"{statistics.median(v):16.3f}" if v else f"{'-':>16s}"
                                       for v in marks[name].values()))


if __name__ == "__main__":
    main()
