"""How long a Ctrl-C waits while the simulation core runs: chunked calls against one long call.

A signal at a random moment of a long ``Simulation.advance``; the time from its delivery to the
``KeyboardInterrupt`` raised by its Python handler, for the default parameters and the largest
the ranges allow (100 kHz current loop, 100 substeps), with the calls chunked (as shipped) and with
one compiled call for the whole advance (as before issue 10), side by side.

    python benchmarks/signal_latency.py [--trials 10]
"""

from __future__ import annotations

import argparse
import random
import signal
import statistics
import time

from bench.simrun import scenario_for
from profiles import model
from sim_backend import engine
from sim_backend.params import SimParams

CASES = {
    "default (10 kHz, 5 substeps)": SimParams(),
    "largest (100 kHz, 100 substeps)": SimParams(substeps=100.0, current_loop_hz=100_000.0, position_loop_hz=10_000.0),
}


def latency_s(params: SimParams, run_s: float) -> float:
    """An interval timer (the kernel delivers SIGALRM whatever Python is doing) stands for Ctrl-C."""
    sim = engine.Simulation(params, "pid", scenario_for(model.load("step")))
    periods = int(run_s * params.current_loop_hz)

    def handler(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGALRM, handler)
    delay = random.uniform(0.2, 0.6)
    due = time.perf_counter() + delay
    signal.setitimer(signal.ITIMER_REAL, delay)
    try:
        sim.advance(periods)
    except KeyboardInterrupt:
        return time.perf_counter() - due
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    raise RuntimeError("the run ended before the signal came; raise run_s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10)
    args = ap.parse_args()
    print(f"{'case':34} {'chunked median ms':>18} {'chunked max ms':>15} {'one call median ms':>19} {'ratio':>7}")
    shipped = engine.CHUNK_RK4_STEPS
    for name, params in CASES.items():
        run_s = 2.0e7 / (params.current_loop_hz * params.substeps)  # 2e7 plant steps: about 2 s of work
        engine.CHUNK_RK4_STEPS = shipped
        chunked = [latency_s(params, run_s) for _ in range(args.trials)]
        engine.CHUNK_RK4_STEPS = 10**15  # one compiled call: the signal waits for the whole advance
        whole = [latency_s(params, run_s) for _ in range(max(3, args.trials // 3))]
        engine.CHUNK_RK4_STEPS = shipped
        med, mx, one = statistics.median(chunked) * 1e3, max(chunked) * 1e3, statistics.median(whole) * 1e3
        print(f"{name:34} {med:18.1f} {mx:15.1f} {one:19.1f} {one / med:7.0f}")


if __name__ == "__main__":
    main()
