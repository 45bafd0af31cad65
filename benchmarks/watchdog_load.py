"""A real-time run with the machine loaded by other processes: does the heartbeat hold the watchdog off?

    python benchmarks/watchdog_load.py [--runs 3] [--duration-s 10] [--burners N] [--devices process thread]

Starts N busy processes (default two per core: the machine fully loaded by another job), then runs
``step`` paced to real time through the whole stack (virtual devices, clients, monitors, recorder),
``--runs`` times at normal priority and as many with the run's threads at SCHED_RR
(bench/priority.py, the heartbeat one above: drivers/link.py), for each place of the virtual devices
(``backend.devices``: a process of their own, or threads of the bench's), interleaved. Prints, side by
side, how each run ended (a watchdog trip shows as device_fault), the longest gap between two
heartbeats the host sent and the longest between two EMA samples it received, from the recorded frames.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

import numpy as np

import drivers.link
from bench import mcaplog, priority
from bench.config import load_config
from bench.devices import open_devices
from bench.recorder import Recorder
from bench.runner import Runner
from profiles import model
from sim_backend.params import SimParams


def one_run(duration_s: float, rt: bool, devices_in: str) -> tuple[str, float, float, str]:
    drivers.link.HEARTBEAT_RT_PRIORITY = drivers.link.HEARTBEAT_RT_PRIORITY if rt else None
    with tempfile.TemporaryDirectory() as tmp, priority.realtime(rt) as scheduling:
        config = load_config(None, env={}, overrides={"backend.realtime": True, "run.output_dir": tmp,
                                                      "backend.devices": devices_in})
        path = os.path.join(tmp, "run.mcap")
        recorder = Recorder(path)
        devices = open_devices(config)
        try:
            result = Runner(devices, config, recorder).run(model.load("step").with_duration(duration_s), SimParams())
        finally:
            devices.close()
            recorder.close()
        log = mcaplog.read(path)
    hb = drivers.link.default_codec()["HOST_HEARTBEAT"].frame_id
    gaps = []
    for bus in {f[0] for f in log.frames()}:
        t = np.array([t for b, rx, fid, _, t in log.frames() if fid == hb and not rx and b == bus], dtype=float)
        gaps.append(np.diff(t).max() / 1e6 if len(t) > 1 else float("nan"))
    host_ns = log.telemetry()["host_time_ns"].astype(float)
    tlm_gap = np.diff(host_ns).max() / 1e6 if len(host_ns) > 1 else float("nan")
    return f"{result.end_cause.value} ({result.detail})", max(gaps), tlm_gap, scheduling


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--duration-s", type=float, default=10.0)
    ap.add_argument("--burners", type=int, default=2 * (os.cpu_count() or 1))
    ap.add_argument("--devices", nargs="+", default=["process", "thread"], choices=["process", "thread"])
    args = ap.parse_args()
    rt_default = drivers.link.HEARTBEAT_RT_PRIORITY
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.burners)]
    try:
        print(f"{args.burners} busy processes on {os.cpu_count()} cores; load average {os.getloadavg()[0]:.1f} at the start")
        print(f"{'devices':8s} {'scheduling':28s} {'max heartbeat gap':>18s} {'max telemetry gap':>18s}  end")
        for rt in (False, True):
            for _ in range(args.runs):
                for devices_in in args.devices:
                    drivers.link.HEARTBEAT_RT_PRIORITY = rt_default
                    end, hb_ms, tlm_ms, scheduling = one_run(args.duration_s, rt, devices_in)
                    print(f"{devices_in:8s} {scheduling:28s} {hb_ms:15.1f} ms {tlm_ms:15.1f} ms  {end}", flush=True)
        print(f"load average {os.getloadavg()[0]:.1f} at the end (heartbeat period 50 ms, watchdog 250 ms,"
              " host telemetry timeout 100 ms)")
    finally:
        for b in burners:
            b.kill()
            b.wait()


if __name__ == "__main__":
    main()
