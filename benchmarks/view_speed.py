"""Seeing runs: a 10-minute 1 kHz run replayed to an .rrd, beside ``rerun mcap convert``; the live stream's cost.

    python benchmarks/view_speed.py [--minutes 10] [--baseline DIR] [--telemetry-timeout S]

Prints, in one run:
- the wall time of ``bench replay RUN.mcap --rerun save:FILE.rrd`` on a run of ``--minutes`` (made
  first with ``bench run step``, as fast as possible), and of ``rerun mcap convert`` on the same file;
- the CPU the live stream adds to runs of 10 s and 30 s paced to real time (``--rerun save:``
  against ``off``): the difference of the two is the streaming's own cost per second, apart from
  its start-up.

``--baseline DIR``: the same measurements with the code in DIR (another checkout, e.g.
``git archive COMMIT | tar -x -C DIR``), side by side with this checkout's, as ratios; the replays
are interleaved, best of 3 each. ``--telemetry-timeout``: the runs' ``run.telemetry_timeout_s``
(default: the configuration's), for a machine so loaded that a run paced to real time aborts.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the commands run outside any checkout: ``python -m bench`` puts its working directory first on the
# path, which from a checkout would run that checkout's code whatever PYTHONPATH says
CWD = tempfile.gettempdir()


def environment(code: Path, timeout_s: float | None) -> dict:
    env = {**os.environ, "RERUN_ANALYTICS": "0", "PYTHONPATH": str(code)}
    if timeout_s is not None:
        env["EMA_BENCH_RUN_TELEMETRY_TIMEOUT_S"] = str(timeout_s)
    return env


def bench(env: dict, *args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bench", *args], capture_output=True, text=True, env=env, cwd=CWD)


def timed(cmd: list[str], env: dict) -> tuple[float, float]:
    """(wall time, CPU time) of a command."""
    t0, c0 = time.perf_counter(), children_cpu()
    subprocess.run(cmd, check=True, capture_output=True, env=env, cwd=CWD)
    return time.perf_counter() - t0, children_cpu() - c0


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def complete_run(env: dict, tmp: Path, *args, tries: int = 3) -> tuple[dict, float]:
    """A run that completed, and the CPU it took (a loaded machine can starve the heartbeat past the
    devices' 0.25 s watchdog: such a run is tried again, up to ``tries`` times, its CPU not counted)."""
    for _ in range(tries):
        before = children_cpu()
        res = bench(env, "run", "step", *args, "--json", "--output-dir", str(tmp))
        cpu = children_cpu() - before
        out = json.loads(res.stdout)
        if out["end_cause"] == "complete":
            return out, cpu
    sys.exit(f"error: the benchmark's run ended '{out['end_cause']}' ({out['detail']}) {tries} times; the machine"
             f" is too loaded (--telemetry-timeout helps against telemetry timeouts, not the devices' watchdog)")


def live_cost(env: dict, tmp: Path) -> tuple[float, float, float]:
    """(CPU the stream adds to a 10 s run, to a 30 s run, per second of streaming)."""
    cpu = {}
    for seconds in (10, 30):
        for mode in ("off", f"save:{tmp / 'live.rrd'}"):
            cpu[seconds, mode.split(":")[0]] = complete_run(env, tmp, "--duration", str(seconds), "--realtime",
                                                            "--rerun", mode)[1]
    extra10 = cpu[10, "save"] - cpu[10, "off"]
    extra30 = cpu[30, "save"] - cpu[30, "off"]
    return extra10, extra30, (extra30 - extra10) / 20.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--baseline", type=Path, default=None, help="a checkout of the code to compare against")
    ap.add_argument("--telemetry-timeout", type=float, default=None)
    args = ap.parse_args()
    codes = {"ours": ROOT}
    if args.baseline is not None:
        codes["baseline"] = args.baseline.resolve()
    envs = {name: environment(code, args.telemetry_timeout) for name, code in codes.items()}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        mcap = complete_run(envs["ours"], tmp, "--duration", str(60 * args.minutes))[0]["mcap"]
        size = os.path.getsize(mcap) / 2**20
        replay = {name: [] for name in codes}
        for i in range(3 if len(codes) > 1 else 2):
            for name, env in envs.items():
                replay[name].append(timed([sys.executable, "-m", "bench", "replay", mcap, "--rerun",
                                           f"save:{tmp / f'{name}{i}.rrd'}"], env))
        convert = min(timed(["rerun", "mcap", "convert", mcap, "-o", str(tmp / f"c{i}.rrd")], envs["ours"])[0]
                      for i in range(2))
        best = {name: min(t[0] for t in times) for name, times in replay.items()}
        cpu = {name: min(t[1] for t in times) for name, times in replay.items()}
        print(f"{args.minutes:g}-minute run at 1 kHz ({size:.1f} MiB MCAP): bench replay to .rrd {best['ours']:.2f} s"
              f" ({cpu['ours']:.2f} s CPU), rerun mcap convert {convert:.2f} s (ratio {best['ours'] / convert:.1f}x)")
        if "baseline" in best:
            print(f"  replay, baseline {best['baseline']:.2f} s ({cpu['baseline']:.2f} s CPU): ours / baseline ="
                  f" {best['ours'] / best['baseline']:.2f} wall, {cpu['ours'] / cpu['baseline']:.2f} CPU")
        for name, env in envs.items():
            extra10, extra30, per_s = live_cost(env, tmp)
            print(f"live stream at 1 kHz, paced to real time ({name}): the stream adds {extra10:.2f} s CPU to a 10 s"
                  f" run and {extra30:.2f} s to a 30 s run; streaming itself: {per_s:.3f} s CPU per second ="
                  f" {100 * per_s:.1f} % of one core, plus {extra10 - 10 * per_s:.2f} s to start (importing rerun,"
                  f" the blueprint)")


if __name__ == "__main__":
    main()
