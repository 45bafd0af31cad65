"""The whole of ``bench run`` on the simulation backend: speed, start-up, the recorder's CPU share, memory.

    python benchmarks/run_speed.py [--repeat 5] [--burners 0 2] [--against DIR] [--whole-only] [--detail] [--long-s 600]

Prints, in one run:
- whole ``bench run step --fast --json`` processes of 2 s and 12 s simulated, the virtual devices in a
  process of their own (``backend.devices = "process"``, the default) and on threads of the bench's
  ("thread"), interleaved, median of ``--repeat``, idle and with N busy processes beside (``--burners``):
  the marginal speed (10 s over the difference of the two), the start-up (the 2 s run's wall time less
  2 s at that speed), the same marginal from the runner's own ``wall_time_s`` (connect to safe: no
  start-up in it), the CPU time of the process and its children (the devices' process, the log writer)
  and its marginal per simulated second (what a run costs, whatever the load), and the ratio of the modes;
  with ``--against DIR`` (another checkout, e.g. ``git archive BASE | tar -x -C DIR``) the same runs of that
  code interleaved with this tree's, each row twice, and the ratios of the start-up and the marginal speed;
- through ``Runner`` in this process, the CPU time per simulated second of each process (the host, the
  devices' own process, the log writer), whatever the machine's load: the busiest bounds the speed;
- with ``--detail``, through ``Runner`` in this process: a 10 s ``step`` as fast as possible, side by side
  with ``bench sim`` of the same profile (no wire) and with the host's clients alone (no recorder); the
  recorder's start, its writer forked and spawned (bench/start_method.py); the recorder's writer CPU time during a 10 s run paced to real time; resident memory through a long run
  (``--long-s`` simulated) as fast as possible.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from bench.config import load_config
from bench.devices import open_devices
from bench.listener import SampleWatcher
from bench.recorder import Recorder
from bench.runner import Runner
from bench.simrun import run_profile
from profiles import model
from sim_backend.params import SimParams


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


ROOT = Path(__file__).resolve().parent.parent
MODES = ("process", "thread")
SHORT_S, LONG_S = 2.0, 12.0


def children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def whole_run(duration_s: float, mode: str, tree: Path = ROOT) -> tuple[float, float, float] | str:
    """Wall time of a whole ``bench run step`` process, its own ``wall_time_s`` (connect to safe) and the CPU
    time of it and its children (the devices' process, the log writer); or how it ended, if not complete.
    ``tree``: the source tree whose code runs (run from a folder outside it, so that no checkout's own code
    comes first on the path)."""
    # speed, not the monitors: a loaded machine must not end a run by the 100 ms telemetry timeout
    env = {**os.environ, "PYTHONPATH": str(tree), "RERUN_ANALYTICS": "0", "EMA_BENCH_BACKEND_DEVICES": mode,
           "EMA_BENCH_RUN_TELEMETRY_TIMEOUT_S": "2"}
    with tempfile.TemporaryDirectory() as tmp:
        t, cpu = time.perf_counter(), children_cpu_s()
        out = subprocess.run([sys.executable, "-m", "bench", "run", "step", "--duration", str(duration_s), "--fast",
                              "--json", "--output-dir", tmp], capture_output=True, text=True, env=env, cwd=tmp)
        wall, cpu = time.perf_counter() - t, children_cpu_s() - cpu
    result = json.loads(out.stdout)
    if result["end_cause"] != "complete":
        return f"{mode} {duration_s:g} s: {result['end_cause']} ({result['detail']})"
    return wall, result["wall_time_s"], cpu


def whole_runs(repeat: int, burners: int, trees: dict[str, Path] | None = None) -> None:
    trees = trees or {"": ROOT}
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(burners)]
    walls = {(t, m, d): [] for t in trees for m in MODES for d in (SHORT_S, LONG_S)}
    ended = []
    try:
        load0 = os.getloadavg()[0]
        for _ in range(repeat):  # interleaved, so that a change in the machine's load hits every case alike
            for mode in MODES:
                for d in (SHORT_S, LONG_S):
                    for name, tree in trees.items():
                        got = whole_run(d, mode, tree)
                        (ended.append if isinstance(got, str) else walls[name, mode, d].append)(got)
        load1 = os.getloadavg()[0]
    finally:
        for b in procs:
            b.kill()
            b.wait()
    print(f"{burners} busy processes beside (load average {load0:.1f} -> {load1:.1f}); median of {repeat},"
          f" whole processes (wall) and the runner's own time (Runner.run, connect to safe):")
    print(f"  {'devices':8s}{'tree':>9s} {'2 s run':>8s} {'12 s run':>9s} {'marginal':>9s} {'start-up':>9s}"
          f" {'Runner.run 2 s':>15s} {'12 s':>6s} {'marginal':>9s} {'CPU 2 s':>8s} {'12 s':>6s} {'CPU/sim s':>10s}")
    speed, startups = {}, {}
    for mode in MODES:
        for name in trees:
            if not (walls[name, mode, SHORT_S] and walls[name, mode, LONG_S]):
                continue
            runs = {d: walls[name, mode, d] for d in (SHORT_S, LONG_S)}
            short, long = (statistics.median(w[0] for w in runs[d]) for d in (SHORT_S, LONG_S))
            in_short, in_long = (statistics.median(w[1] for w in runs[d]) for d in (SHORT_S, LONG_S))
            cpu_short, cpu_long = (statistics.median(w[2] for w in runs[d]) for d in (SHORT_S, LONG_S))
            speed[name, mode] = (LONG_S - SHORT_S) / (long - short)
            inner = (LONG_S - SHORT_S) / (in_long - in_short)
            startups[name, mode] = startup = short - SHORT_S / speed[name, mode]
            per_s = (cpu_long - cpu_short) / (LONG_S - SHORT_S)
            print(f"  {mode:8s}{name:>9s} {short:7.2f}s {long:8.2f}s {speed[name, mode]:8.1f}x {startup:8.2f}s"
                  f" {in_short:14.2f}s {in_long:5.2f}s {inner:8.1f}x {cpu_short:7.2f}s {cpu_long:5.2f}s"
                  f" {per_s:9.3f}s", flush=True)
    for name in trees:
        if (name, "process") in speed and (name, "thread") in speed:
            print(f"  {name or 'this tree'}: marginal speed (whole processes), process / thread:"
                  f" {speed[name, 'process'] / speed[name, 'thread']:.2f}")
    if len(trees) == 2:
        this, other = trees
        for mode in MODES:
            if (this, mode) in speed and (other, mode) in speed:
                print(f"  {mode}: start-up {this} / {other} {startups[this, mode] / startups[other, mode]:.2f},"
                      f" marginal speed {this} / {other} {speed[this, mode] / speed[other, mode]:.2f}")
    for text in ended:
        print(f"  not complete, left out: {text}")


def self_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def cpu_split(duration_s: float, mode: str) -> tuple[float, float, float]:
    """CPU seconds of one run through ``Runner`` here, as fast as possible: this process (the host: clients,
    monitors, recorder's sender; with "thread" the devices too), the devices' own process, the log writer."""
    with tempfile.TemporaryDirectory() as tmp:
        config = load_config(None, env={}, overrides={"run.output_dir": tmp, "backend.devices": mode,
                                                      "run.telemetry_timeout_s": 2.0})
        recorder = Recorder(os.path.join(tmp, "run.mcap"))
        devices = open_devices(config)
        try:
            runner = Runner(devices, config, recorder)
            t0 = self_cpu_s()
            result = runner.run(model.load("step").with_duration(duration_s), SimParams())
            host = self_cpu_s() - t0
        finally:
            devices.close()
            recorder.close()
    assert result.end_cause.value == "complete", result.detail
    device = devices.process.cpu_s if devices.process is not None else 0.0
    return host, device or 0.0, recorder.cpu_s


def cpu_shares(repeat: int) -> None:
    """Where a simulated second's CPU goes, per process: what bounds the run's speed once each has a core."""
    print(f"CPU per simulated second, as fast as possible, by process (12 s run less 2 s run, median of {repeat};"
          f" load average {os.getloadavg()[0]:.1f}):")
    print(f"  {'devices':8s} {'host':>8s} {'devices':>8s} {'writer':>8s} {'busiest':>8s}")
    for mode in MODES:
        runs = {d: [cpu_split(d, mode) for _ in range(repeat)] for d in (SHORT_S, LONG_S)}
        per_s = [(statistics.median(r[i] for r in runs[LONG_S]) - statistics.median(r[i] for r in runs[SHORT_S]))
                 / (LONG_S - SHORT_S) for i in range(3)]
        print(f"  {mode:8s} {per_s[0]:7.3f}s {per_s[1]:7.3f}s {per_s[2]:7.3f}s {max(per_s):7.3f}s"
              f"  (1 / busiest = {1 / max(per_s):.0f}x: the speed this split allows with a core per process)",
              flush=True)


def full_run(duration_s: float, realtime: bool = False, record: bool = True, on_sample=None):
    with tempfile.TemporaryDirectory() as tmp:
        # speed, not the monitors: a loaded machine must not end a run by the 100 ms telemetry timeout
        config = load_config(None, env={}, overrides={"backend.realtime": realtime, "run.output_dir": tmp,
                                                      "run.telemetry_timeout_s": 2.0})
        recorder = Recorder(os.path.join(tmp, "run.mcap"))
        if not record:  # the clients and monitors alone: nothing written
            recorder.attach = lambda link, bus: None
            recorder.on_ema = recorder.on_load = lambda s: None
        devices = open_devices(config)
        try:
            runner = Runner(devices, config, recorder, listeners=[SampleWatcher(on_sample)] if on_sample else [])
            t0 = time.perf_counter()
            result = runner.run(model.load("step").with_duration(duration_s), SimParams())
            wall = time.perf_counter() - t0
        finally:
            devices.close()
            recorder.close()
        size = os.path.getsize(os.path.join(tmp, "run.mcap"))
    assert result.end_cause.value == "complete", result.detail
    return wall, recorder, size


def recorder_start_s(method: str, tries: int = 5) -> float:
    """Best time from ``Recorder(path)`` to its writer's ready handshake, forked (this process runs one
    thread) or spawned (a thread is running: bench/start_method.py)."""
    stop = threading.Event()
    other = threading.Thread(target=stop.wait) if method == "spawn" else None
    if other is not None:
        other.start()
    best = float("inf")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for i in range(tries):
                t0 = time.perf_counter()
                recorder = Recorder(os.path.join(tmp, f"{i}.mcap"))
                best = min(best, time.perf_counter() - t0)
                assert recorder.start_method == method
                recorder.close()
    finally:
        stop.set()
        if other is not None:
            other.join()
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--burners", type=int, nargs="+", default=[0, 2], help="busy processes beside, per row")
    ap.add_argument("--detail", action="store_true", help="also the in-process figures, recorder and memory")
    ap.add_argument("--long-s", type=float, default=600.0, help="--detail: simulated seconds of the memory run")
    ap.add_argument("--against", type=Path, default=None, help="another source tree, run beside this one")
    ap.add_argument("--whole-only", action="store_true", help="only the whole processes' table")
    args = ap.parse_args()
    trees = {"this": ROOT, "against": args.against.resolve()} if args.against is not None else None
    for tree in (trees or {"": ROOT}).values():
        whole_run(0.2, "process", tree)  # kernels compiled and cached, files in the page cache
    if not args.whole_only:
        cpu_shares(args.repeat)
    for burners in args.burners:
        whole_runs(args.repeat, burners, trees)
    if args.detail:
        detail(args.long_s)


def detail(long_s: float) -> None:
    full_run(0.2)  # kernels loaded, caches warm

    prof = model.load("step").with_duration(10.0)
    sim = min(run_profile(prof, SimParams(), "pid").wall_time_s for _ in range(3))
    walls = [full_run(10.0)[0] for _ in range(3)]
    bare = min(full_run(10.0, record=False)[0] for _ in range(3))
    wall = min(walls)
    print(f"bench run step, 10 s simulated, as fast as possible: {wall:.2f} s wall = {10 / wall:.1f}x real time"
          f" (runs: {', '.join(f'{w:.2f}' for w in walls)})")
    print(f"  same run without the recorder: {bare:.2f} s = {10 / bare:.1f}x;"
          f" bench sim (no wire): {sim:.3f} s = {10 / sim:.0f}x; wire/sim {wall / sim:.0f}x slower")

    fork, spawn = recorder_start_s("fork"), recorder_start_s("spawn")
    print(f"recorder start to its writer's ready (best of 5): forked {1e3 * fork:.0f} ms, spawned {1e3 * spawn:.0f} ms"
          f" ({spawn / fork:.0f}x; bench run forks: it starts the recorder with one thread)")

    wall_rt, recorder, size = full_run(10.0, realtime=True)
    print(f"recorder at 1 kHz telemetry, 10 s in real time ({wall_rt:.2f} s wall): writer thread {recorder.cpu_s:.3f} s CPU"
          f" = {100 * recorder.cpu_s / wall_rt:.1f} % of one core; {recorder.messages_written} messages,"
          f" {recorder.frames_written} raw frames, {size / 2**20:.2f} MiB")

    samples: list[tuple[float, float]] = []
    stop = threading.Event()

    def sampler():
        while not stop.wait(0.5):
            samples.append((latest[0], rss_mb()))

    latest = [0.0]
    thread = threading.Thread(target=sampler, daemon=True)
    thread.start()
    wall_long, _, size = full_run(long_s, on_sample=lambda s: latest.__setitem__(0, s.t_s))
    stop.set()
    thread.join()
    during = [(t, r) for t, r in samples if t < long_s - 1.0]  # before the last second's samples
    points = []
    for m in (0.1, 0.25, 0.5, 0.75, 0.99):
        t, r = min(during, key=lambda p: abs(p[0] - m * long_s))
        points.append(f"{t:4.0f} s {r:6.1f} MiB")
    settled = [r for t, r in during if t >= 0.1 * long_s]
    print(f"memory over {long_s:g} s simulated ({wall_long:.0f} s wall, log {size / 2**20:.1f} MiB), resident:"
          f" {'; '.join(points)}; from 10 % to the end of the samples min {min(settled):.1f}, max {max(settled):.1f} MiB;"
          f" peak after the run, while the metrics read the samples back: {max(r for _, r in samples):.1f} MiB")


if __name__ == "__main__":
    main()
