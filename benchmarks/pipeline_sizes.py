"""The full-stack run's hand-off sizes, patched in one process and measured side by side: what they cost and save.

    python benchmarks/pipeline_sizes.py [--repeat 3] [--burners 2] [NAME=K:V,K:V ...]

Each variant sets the constants that size the hand-offs of a run as fast as possible, then runs a 12 s and
a 2 s ``step`` through ``Runner`` in this process (devices in their own process, forked from this one, so
they take the patched values): ``C`` the virtual EMA's samples a call (``FAST_CHUNK_SAMPLES``), ``R`` its
run-ahead on the line (``RUN_AHEAD_BYTES``), ``B`` the recorder's queue bound (``BACKLOG_SAMPLES``), ``D`` its
device time a batch (``BATCH_DEVICE_S``), ``O`` its batches outstanding (``OUTSTANDING``), ``P`` its pipe's
bytes (``PIPE_BYTES``), ``F`` the writer's chunk span (``FLUSH_DEVICE_S``). Variants run interleaved,
``--repeat`` times, with ``--burners`` busy processes beside; printed per variant: the marginal speed (10 s
over the difference of the two runs' walls), median and each, and the CPU per simulated second of the
host (this process), the devices' process and the log writer. Example: ``C100=C:100 big=C:400,B:400,F:0.4``.
The writer's sizes (B, D, F) no longer trade against what a kill -9 loses once ``bench recover`` has read the run's
journal (bench/journal.py); the log as the kill left it does lose more: ``benchmarks/kill9.py`` measures both.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

import bench.mcapwriter as writer
import bench.recorder as recorder_mod
from bench.config import load_config
from bench.devices import open_devices
from bench.runner import Runner
from profiles import model
from sim_backend import virtual_ema
from sim_backend.params import SimParams

SIZES = {"C": (virtual_ema, "FAST_CHUNK_SAMPLES", int), "R": (virtual_ema, "RUN_AHEAD_BYTES", int),
         "B": (recorder_mod, "BACKLOG_SAMPLES", int), "D": (recorder_mod, "BATCH_DEVICE_S", float),
         "O": (recorder_mod, "OUTSTANDING", int), "P": (recorder_mod, "PIPE_BYTES", int),
         "F": (writer, "FLUSH_DEVICE_S", float)}


def committed() -> dict:
    return {key: getattr(module, name) for key, (module, name, _) in SIZES.items()}


def apply(sizes: dict) -> None:
    for key, value in sizes.items():
        module, name, _ = SIZES[key]
        setattr(module, name, value)


def one(duration_s: float) -> tuple[float, tuple[float, float, float]]:
    """Wall time of ``Runner.run`` and the CPU seconds of the host, the devices' process and the writer."""
    with tempfile.TemporaryDirectory() as tmp:
        config = load_config(None, env={}, overrides={"run.output_dir": tmp, "run.telemetry_timeout_s": 2.0})
        recorder = recorder_mod.Recorder(os.path.join(tmp, "run.mcap"))
        devices = open_devices(config)
        try:
            t0, c0 = time.perf_counter(), time.process_time()
            result = Runner(devices, config, recorder).run(model.load("step").with_duration(duration_s), SimParams())
            wall, host = time.perf_counter() - t0, time.process_time() - c0
        finally:
            devices.close()
            recorder.close()
    assert result.end_cause.value == "complete", result.detail
    return wall, (host, devices.process.cpu_s or 0.0, recorder.cpu_s)


def parse(spec: str, base: dict) -> tuple[str, dict]:
    name, _, pairs = spec.partition("=")
    sizes = dict(base)
    for pair in filter(None, pairs.split(",")):
        key, _, value = pair.partition(":")
        if key not in SIZES:
            raise SystemExit(f"{spec}: unknown size '{key}' (one of {', '.join(SIZES)})")
        sizes[key] = SIZES[key][2](value)
    return name, sizes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("variants", nargs="*", help="NAME=K:V,K:V (K one of C R B D O P F)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--burners", type=int, default=2, help="busy processes beside")
    args = ap.parse_args()
    base = committed()
    variants = dict([("committed", base)] + [parse(spec, base) for spec in args.variants])
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.burners)]
    got: dict[str, list] = {name: [] for name in variants}
    try:
        for _ in range(args.repeat):
            for name, sizes in variants.items():
                apply(sizes)
                (long_wall, long_cpu), (short_wall, short_cpu) = one(12.0), one(2.0)
                got[name].append((10.0 / (long_wall - short_wall),
                                  [(a - b) / 10.0 * 1000 for a, b in zip(long_cpu, short_cpu)]))
    finally:
        apply(base)
        for proc in burners:
            proc.kill()
            proc.wait()
    print(f"12 s less 2 s through Runner, {args.burners} busy processes beside, median of {args.repeat}:")
    for name, runs in got.items():
        cpu = [statistics.median(c[i] for _, c in runs) for i in range(3)]
        sizes = " ".join(f"{k}={v:g}" for k, v in variants[name].items())
        print(f"  {name:10s} {sizes}\n             marginal {statistics.median(s for s, _ in runs):5.1f}x"
              f" (each {' '.join(f'{s:.1f}' for s, _ in runs)}); CPU ms per simulated second: host {cpu[0]:.1f},"
              f" devices {cpu[1]:.1f}, writer {cpu[2]:.1f}, all {sum(cpu):.1f}")


if __name__ == "__main__":
    main()
