"""The whole of ``bench run`` on the simulation backend: speed, the recorder's CPU share, memory over a long run.

    python benchmarks/run_speed.py [--long-s 600]

Prints, in one run:
- a 10 s ``step`` through the whole stack (virtual EMA on a pty, virtual load simulator on the
  in-process CAN bus, host clients, monitors, MCAP recorder) as fast as possible, side by side with
  ``bench sim`` of the same profile (no wire) and with the host's clients alone (no recorder);
- the recorder's start, its writer forked and spawned (bench/start_method.py);
- the recorder's writer thread's CPU time during a 10 s run paced to real time, as a share of one core;
- resident memory sampled through a long run (default 600 s simulated), as fast as possible.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time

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
    ap.add_argument("--long-s", type=float, default=600.0, help="simulated seconds of the memory run")
    args = ap.parse_args()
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
    wall_long, _, size = full_run(args.long_s, on_sample=lambda s: latest.__setitem__(0, s.t_s))
    stop.set()
    thread.join()
    during = [(t, r) for t, r in samples if t < args.long_s - 1.0]  # before the last second's samples
    points = []
    for m in (0.1, 0.25, 0.5, 0.75, 0.99):
        t, r = min(during, key=lambda p: abs(p[0] - m * args.long_s))
        points.append(f"{t:4.0f} s {r:6.1f} MiB")
    settled = [r for t, r in during if t >= 0.1 * args.long_s]
    print(f"memory over {args.long_s:g} s simulated ({wall_long:.0f} s wall, log {size / 2**20:.1f} MiB), resident:"
          f" {'; '.join(points)}; from 10 % to the end of the samples min {min(settled):.1f}, max {max(settled):.1f} MiB;"
          f" peak after the run, while the metrics read the samples back: {max(r for _, r in samples):.1f} MiB")


if __name__ == "__main__":
    main()
