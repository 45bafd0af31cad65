"""kill -9 at random moments of a run: how much of the run does the log lose, against the device's counter?

    python benchmarks/kill9.py [--trials 20] [--duration-s 10] [--burners N]

Each trial runs ``bench run step`` in a process group of its own, with a fault plan that makes the
virtual EMA (in the devices' own process, or on a thread of the bench's with ``backend.devices =
"thread"``) send SIGKILL, by pid, at a random sample: to the bench's whole group (the bench and its log
writer) or to the bench alone (the writer then finishes the file). The sample counter at the kill is
known exactly; the loss is that minus the samples in the log, in device time (with the devices in their
own process, the samples on the line at the kill are lost with the bench). Two losses are printed: the
log's as the kill left it, and after ``bench recover``, which adds what the run's journal holds beyond it
(bench/journal.py: every item the recorder was given, on disk as it was given). Killed alone, the bench
leaves its writer to write the journal's tail, so both are the same.
Real time and as fast as possible; the bounds are 0.3 s and 0.5 s of device time (issue 10). With
``--burners N``, N busy processes run beside: a starved machine fills every queue on the way to the disk.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import journal, mcaplog
from sim_backend.virtual_ema import FAST_CHUNK_SAMPLES

BOUND_S = {"--realtime": 0.3, "--fast": 0.5}


def _last(path: Path) -> int:
    log = mcaplog.read(path, topics={"/ema/telemetry"})
    counters = [m.sample_counter for _, m in log.messages["/ema/telemetry"]]
    return max(counters) + 1 if counters else 0


def trial(mode: str, target: str, at_s: float, duration_s: float) -> tuple[float, float] | str:
    """Device seconds lost, in the log and after ``bench recover``; or, when the run ended before the kill
    came, how it ended."""
    with tempfile.TemporaryDirectory() as tmp:
        plan = Path(tmp) / "kill.toml"
        plan.write_text(f'[[fault]]\nkind = "kill"\nat_s = {at_s}\ntarget = "{target}"\n')
        proc = subprocess.Popen([sys.executable, "-m", "bench", "run", "step", "--duration", str(duration_s), mode,
                                 "--json", "--output-dir", tmp, "--inject", str(plan)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
                                env={**os.environ, "RERUN_ANALYTICS": "0", "EMA_BENCH_RUN_TELEMETRY_TIMEOUT_S": "2"})
        proc.wait(timeout=120)
        (path,) = Path(tmp).glob("*.mcap")
        if proc.returncode != -9:
            return f"exit {proc.returncode}: {mcaplog.read(path).end_cause}"
        deadline = time.monotonic() + 15
        while target == "bench" and time.monotonic() < deadline and not mcaplog.read(path).complete:
            time.sleep(0.1)  # the writer outlives the bench and finishes the file
        in_log = _last(path)
        recovered = in_log
        if journal.beside(path).is_dir():
            fixed = Path(tmp) / "recovered.mcap"
            subprocess.run([sys.executable, "-m", "bench", "recover", str(path), "-o", str(fixed)], check=True,
                           stdout=subprocess.DEVNULL, env={**os.environ, "RERUN_ANALYTICS": "0"})
            recovered = _last(fixed)
    # the plan's faults are carried out before a chunk of samples is simulated (sim_backend/virtual_ema.py): in
    # real time a sample, as fast as possible FAST_CHUNK_SAMPLES; samples 0 .. killed_at - 1 were sent
    chunk = 1 if mode == "--realtime" else FAST_CHUNK_SAMPLES
    killed_at = math.ceil(round(at_s * 1000) / chunk) * chunk
    return (killed_at - in_log) / 1000.0, (killed_at - recovered) / 1000.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--duration-s", type=float, default=10.0)
    ap.add_argument("--modes", nargs="+", default=["realtime", "fast"], choices=["realtime", "fast"])
    ap.add_argument("--targets", nargs="+", default=["group", "bench"], choices=["group", "bench"])
    ap.add_argument("--each", action="store_true", help="also print every trial's loss")
    ap.add_argument("--burners", type=int, default=0, help="busy processes beside")
    args = ap.parse_args()
    rng = random.Random(1)
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.burners)]
    try:
        trials(args, rng)
    finally:
        for proc in burners:
            proc.kill()
            proc.wait()


def trials(args, rng: random.Random) -> None:
    print(f"{'mode':12s} {'killed':7s} {'trials':>6s} {'lost in the log, device s: median':>34s} {'max':>7s}"
          f" {'recovered: median':>18s} {'max':>7s} {'bound':>6s}  runs that ended before the kill")
    for mode in [f"--{m}" for m in args.modes]:
        for target in args.targets:
            results = [trial(mode, target, round(rng.uniform(0.5, args.duration_s - 1.0), 3), args.duration_s)
                       for _ in range(args.trials)]
            lost = [r[0] for r in results if isinstance(r, tuple)]
            after = [r[1] for r in results if isinstance(r, tuple)]
            early = [r for r in results if isinstance(r, str)]
            print(f"{mode[2:]:12s} {target:7s} {len(lost):6d} {np.median(lost):34.3f} {max(lost):7.3f}"
                  f" {np.median(after):18.3f} {max(after):7.3f} {BOUND_S[mode]:6.1f}  {'; '.join(early) or 'none'}",
                  flush=True)
            if args.each:
                print("    each, in the log: " + " ".join(f"{r:.3f}" for r in lost), flush=True)
                print("    each, recovered:  " + " ".join(f"{r:.3f}" for r in after), flush=True)


if __name__ == "__main__":
    main()
