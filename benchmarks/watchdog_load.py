"""A real-time run with the machine loaded by other processes: does the heartbeat hold the watchdog off?

    python benchmarks/watchdog_load.py [--runs 3] [--duration-s 10] [--burners N] [--rt-burners K]
        [--devices process thread] [--beat native python] [--scheduling normal rt]

Starts N busy processes (default two per core: the machine fully loaded by another job), then runs
``step`` paced to real time through the whole stack (virtual devices, clients, monitors, recorder),
``--runs`` times at normal priority and as many with the run's threads at SCHED_RR
(bench/priority.py, the heartbeat one above: drivers/link.py), for each place of the virtual devices
(``backend.devices``: a process of their own, or threads of the bench's), interleaved. Prints, side by
side, how each run ended (a watchdog trip shows as device_fault), the longest gap between two
heartbeats the host sent and the longest between two EMA samples it received, from the recorded frames.

``--rt-burners K``: K of the busy processes at the run's own real-time priority (SCHED_RR 10), as another
engineer's real-time run is: they preempt the bench's threads at that priority, one of them holding the
interpreter's lock, which is what silenced a Python heartbeat (drivers/heartbeat.py). ``--beat``: the host
heartbeat sent by the compiled loop (``native``, the default where the line is a descriptor) or by the
link's Python thread (``python``, as before), interleaved.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

import numpy as np

import drivers.heartbeat
import drivers.link
from bench import mcaplog, priority
from bench.config import load_config
from bench.devices import open_devices
from bench.recorder import Recorder
from bench.runner import Runner
from profiles import model
from sim_backend.params import SimParams

NATIVE_BEAT = drivers.heartbeat.native_beat


def one_run(duration_s: float, rt: bool, devices_in: str, beat: str = "native") -> tuple[str, float, float, str]:
    drivers.heartbeat.native_beat = NATIVE_BEAT if beat == "native" else (lambda *a, **k: None)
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
    ap.add_argument("--rt-burners", type=int, default=0, help="how many of the busy processes run at SCHED_RR 10")
    ap.add_argument("--devices", nargs="+", default=["process", "thread"], choices=["process", "thread"])
    ap.add_argument("--beat", nargs="+", default=["native", "python"], choices=["native", "python"])
    ap.add_argument("--scheduling", nargs="+", default=["normal", "rt"], choices=["normal", "rt"])
    args = ap.parse_args()
    rt_default = drivers.link.HEARTBEAT_RT_PRIORITY
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.burners)]
    for b in burners[:args.rt_burners]:
        os.sched_setscheduler(b.pid, os.SCHED_RR, os.sched_param(priority.RT_PRIORITY))
    try:
        print(f"{args.burners} busy processes ({args.rt_burners} at SCHED_RR {priority.RT_PRIORITY}) on"
              f" {os.cpu_count()} cores; load average {os.getloadavg()[0]:.1f} at the start")
        print(f"{'devices':8s} {'beat':7s} {'scheduling':28s} {'max heartbeat gap':>18s} {'max telemetry gap':>18s}  end")
        for rt in [name == "rt" for name in args.scheduling]:
            for _ in range(args.runs):
                for devices_in in args.devices:
                    for beat in args.beat:
                        drivers.link.HEARTBEAT_RT_PRIORITY = rt_default
                        end, hb_ms, tlm_ms, scheduling = one_run(args.duration_s, rt, devices_in, beat)
                        print(f"{devices_in:8s} {beat:7s} {scheduling:28s} {hb_ms:15.1f} ms {tlm_ms:15.1f} ms  {end}",
                              flush=True)
        print(f"load average {os.getloadavg()[0]:.1f} at the end (heartbeat period 50 ms, watchdog 250 ms,"
              " host telemetry timeout 100 ms)")
    finally:
        for b in burners:
            b.kill()
            b.wait()


if __name__ == "__main__":
    main()
