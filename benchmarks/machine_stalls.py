"""How often, and for how long, this machine stops running its processes, with nothing of EMA Bench running.

One process per processor, each pinned to its own, sleeps 1 ms at a time and notes every wake-up later than
``--threshold-ms``. Gaps seen on every processor at the same moment are the machine freezing (a virtual
machine's processors descheduled by its host), not one process being starved. drivers/stalls.py is why this
matters: the bench's timeouts and the virtual devices' watchdogs discount such spans (docs/RELIABILITY.md).

    python benchmarks/machine_stalls.py --duration 150
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time


def watch(cpu: int, duration_s: float, threshold_s: float, out) -> None:
    os.sched_setaffinity(0, {cpu})
    gaps = []
    t0 = last = time.monotonic()
    sleeps = 0
    while last - t0 < duration_s:
        time.sleep(0.001)
        now = time.monotonic()
        if now - last > threshold_s:
            gaps.append((last - t0, now - last))
        last = now
        sleeps += 1
    out.put((cpu, sleeps, gaps))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0, help="seconds to watch")
    ap.add_argument("--threshold-ms", type=float, default=20.0, help="a wake-up this late is a gap")
    args = ap.parse_args()
    cpus = sorted(os.sched_getaffinity(0))
    out = mp.get_context("spawn").Queue()
    procs = [mp.get_context("spawn").Process(target=watch, args=(c, args.duration, args.threshold_ms / 1e3, out))
             for c in cpus]
    for p in procs:
        p.start()
    results = sorted(out.get() for _ in procs)
    for p in procs:
        p.join()
    with open("/proc/loadavg") as f:
        load = f.read().split()[0]
    print(f"{args.duration:g} s on {len(cpus)} processors, load average {load} at the end,"
          f" gaps over {args.threshold_ms:g} ms:")
    for cpu, sleeps, gaps in results:
        longest = max((g for _, g in gaps), default=0.0)
        print(f"  cpu{cpu}: {len(gaps)} gaps in {sleeps} sleeps, longest {longest * 1e3:.1f} ms")
    # the same moment on every processor (within 20 ms): the machine stopped, not one process
    first, *others = [gaps for _, _, gaps in results]
    together = [(t, g) for t, g in first if all(any(abs(t - u) < 0.02 for u, _ in o) for o in others)]
    print(f"  on every processor at once: {len(together)}"
          + "".join(f"\n    at {t:7.2f} s: {g * 1e3:.1f} ms" for t, g in together if g > 0.05))


if __name__ == "__main__":
    main()
