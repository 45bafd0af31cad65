"""The real-time soak: one long `bench run` with the whole stack, its memory and CPU sampled as it runs.

`bench run PROFILE --realtime --duration D` runs as a child process, exactly as an engineer would
start it. Every ``--interval`` seconds the harness reads, from /proc, the resident memory and CPU
time of the bench and of every process under it (the log writer, device processes), and the
machine's load average. At the end it reads the run's own result (end cause, samples, dropped
samples, verdict) and the log (`bench inspect`: complete, telemetry samples, gaps), and prints:

- memory over time: the bench's resident MB at each tenth of the run, its growth over the second
  half (MB an hour, least squares: a leak shows as a slope, start-up does not), and its peak;
- CPU: each process's share of one core over the run, and per tenth;
- the load average the machine had meanwhile (other work on it is part of the result);
- samples the devices made against samples in the log, dropped samples, the end cause, the verdict.

    python benchmarks/soak.py [--duration 3600] [--profile multistep] [--interval 5]
                              [--config bench.toml] [--telemetry-timeout-s S] [--json out.json]

``--telemetry-timeout-s`` writes a bench.toml with that `run.telemetry_timeout_s` for the run (say
so when quoting a figure): on a loaded machine the default 0.1 s ends a real-time run early, which
is itself a finding, but then says nothing about the hour. The exit code is the bench's.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
PAGE_KB = os.sysconf("SC_PAGE_SIZE") // 1024
SAMPLE_RATE_HZ = 1000.0  # the bench's telemetry rate (bench/simrun.py DEFAULT_SAMPLE_RATE_HZ)


@dataclass
class Proc:
    pid: int
    name: str
    rss_mb: float
    cpu_s: float  # user + system, since the process started


@dataclass
class Sample:
    t_s: float  # since the bench was started
    load_1min: float
    procs: list[Proc] = field(default_factory=list)


def _stat(pid: int) -> tuple[int, str, float, float] | None:
    """(parent pid, name, CPU seconds, resident MB) of a live process; None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            raw = f.read()
        with open(f"/proc/{pid}/statm") as f:
            resident_pages = int(f.read().split()[1])
    except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
        return None
    name = raw[raw.index("(") + 1:raw.rindex(")")]
    rest = raw[raw.rindex(")") + 2:].split()  # field 3 (state) onwards
    ppid, utime, stime = int(rest[1]), int(rest[11]), int(rest[12])
    return ppid, name, (utime + stime) / CLOCK_TICKS, resident_pages * PAGE_KB / 1024


def tree(root: int) -> list[Proc]:
    """``root`` and every process under it, the root first."""
    parents: dict[int, list[int]] = {}
    info = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            st = _stat(int(entry))
            if st is not None:
                info[int(entry)] = st
                parents.setdefault(st[0], []).append(int(entry))
    out, todo = [], [root]
    while todo:
        pid = todo.pop(0)
        if pid in info:
            _, name, cpu_s, rss_mb = info[pid]
            out.append(Proc(pid, name, rss_mb, cpu_s))
            todo += sorted(parents.get(pid, []))
    return out


def _load_1min() -> float:
    with open("/proc/loadavg") as f:
        return float(f.read().split()[0])


def slope_mb_per_h(points: list[tuple[float, float]]) -> float | None:
    """Least-squares slope of (t_s, MB) in MB an hour; None for fewer than 3 points."""
    if len(points) < 3:
        return None
    n = len(points)
    mt = sum(t for t, _ in points) / n
    mm = sum(m for _, m in points) / n
    var = sum((t - mt) ** 2 for t, _ in points)
    if var == 0:
        return None
    return sum((t - mt) * (m - mm) for t, m in points) / var * 3600.0


# `bench` as `python -m bench` runs it, noting its own peak resident memory (VmHWM) as it exits
HWM_AT_EXIT = """
import atexit, os, runpy, sys
def note():
    with open(os.environ["SOAK_HWM_FILE"], "w") as f:
        f.write(next(line for line in open("/proc/self/status") if line.startswith("VmHWM:")))
atexit.register(note)
sys.argv = ["bench", *sys.argv[1:]]
runpy.run_module("bench", run_name="__main__")
"""


def soak(args) -> dict:
    folder = Path(args.output_dir or tempfile.mkdtemp(prefix="soak-"))
    folder.mkdir(parents=True, exist_ok=True)
    config = args.config
    if args.telemetry_timeout_s is not None:
        config = str(folder / "soak-bench.toml")
        Path(config).write_text(f"[run]\ntelemetry_timeout_s = {args.telemetry_timeout_s!r}\n")
    hwm_file = folder / "bench-hwm"
    command = [sys.executable, "-c", HWM_AT_EXIT, "run", args.profile, "--realtime", "--duration", str(args.duration),
               "--output-dir", str(folder), "--json"]
    if config:
        command += ["--config", config]
    env = {**os.environ, "RERUN_ANALYTICS": "0", "SOAK_HWM_FILE": str(hwm_file)}
    print(f"soak: bench {' '.join(command[3:])}", file=sys.stderr)
    started = time.monotonic()
    proc = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    samples: list[Sample] = []
    previous = signal.signal(signal.SIGINT, lambda *_: proc.send_signal(signal.SIGINT))  # an abort, as a Ctrl-C
    try:
        next_at, next_note = started, started + 60.0
        while proc.poll() is None:
            now = time.monotonic()
            if now >= next_at:
                procs = tree(proc.pid)
                if procs:
                    samples.append(Sample(now - started, _load_1min(), procs))
                next_at += args.interval
            if now >= next_note and samples:
                s = samples[-1]
                print(f"soak: {s.t_s:7.0f} s  bench {s.procs[0].rss_mb:7.1f} MB  load {s.load_1min:.2f}",
                      file=sys.stderr)
                next_note += 60.0
            time.sleep(min(0.2, max(0.0, next_at - time.monotonic())))
        stdout, stderr = proc.communicate()
        # the bench's own high-water mark, as it exits: the end-of-run metrics take well under a sampling
        # interval, so the samples alone can miss their peak
        peak_mb = int(hwm_file.read_text().split()[1]) / 1024 if hwm_file.exists() else None
    finally:
        signal.signal(signal.SIGINT, previous)
    wall_s = time.monotonic() - started
    result = _json(stdout)
    summary = {"command": command, "exit_code": proc.returncode, "wall_s": wall_s, "stderr": stderr.strip()[-2000:],
               "result": {k: result.get(k) for k in ("end_cause", "detail", "passed", "samples", "dropped_samples",
                                                      "sim_time_s", "wall_time_s", "mcap")},
               "log": _inspect(result.get("mcap"), env), "samples": [asdict(s) for s in samples],
               "telemetry_timeout_s": args.telemetry_timeout_s, "config": config, "peak_rss_mb": peak_mb}
    return summary


def _json(text: str) -> dict:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return {}


def _inspect(mcap: str | None, env: dict) -> dict:
    if not mcap:
        return {}
    res = subprocess.run([sys.executable, "-m", "bench", "inspect", mcap, "--json"], env=env, capture_output=True,
                         text=True)
    got = _json(res.stdout)
    return {k: got.get(k) for k in ("complete", "duration_s", "telemetry_samples", "dropped_samples", "end_cause",
                                    "corruption")}


def report(summary: dict, duration_s: float) -> None:
    samples = [Sample(s["t_s"], s["load_1min"], [Proc(**p) for p in s["procs"]]) for s in summary["samples"]]
    res, log = summary["result"], summary["log"]
    print(f"command: bench {' '.join(summary['command'][3:])}")
    if summary["telemetry_timeout_s"] is not None:
        print(f"  with run.telemetry_timeout_s = {summary['telemetry_timeout_s']} (not the default 0.1 s)")
    print(f"wall time {summary['wall_s']:.1f} s; exit {summary['exit_code']}; end cause {res.get('end_cause')}"
          f" ({res.get('detail') or ''}); verdict {'PASS' if res.get('passed') else 'FAIL'}")
    if not samples:
        print("no sample of the bench's processes was taken")
        return
    loads = [s.load_1min for s in samples]
    print(f"load average (1 min) meanwhile: min {min(loads):.2f}, median {sorted(loads)[len(loads) // 2]:.2f},"
          f" max {max(loads):.2f} on {os.cpu_count()} cores")
    asked = int(round(duration_s * SAMPLE_RATE_HZ))
    print(f"samples: {res.get('samples')} received of the {asked} asked for; dropped "
          f"{res.get('dropped_samples')}; the log: {log.get('telemetry_samples')} telemetry samples, "
          f"{log.get('dropped_samples')} gaps, {'complete' if log.get('complete') else 'NOT complete'}"
          f"{', corrupt: ' + str(log.get('corruption')) if log.get('corruption') else ''}")
    main = [(s.t_s, s.procs[0].rss_mb) for s in samples]
    span = main[-1][0]
    steady = [p for p in main if 0.5 * span <= p[0] <= 0.95 * span]  # past start-up, before the run's end
    growth = slope_mb_per_h(steady)
    print(f"bench resident memory: first {main[0][1]:.1f} MB, last {main[-1][1]:.1f} MB, peak "
          f"{max(m for _, m in main):.1f} MB; growth from half-way to 95 % of the run "
          f"{'n/a' if growth is None else f'{growth:+.1f} MB/h'}; high-water mark "
          f"{'n/a' if summary['peak_rss_mb'] is None else format(summary['peak_rss_mb'], '.1f')} MB"
          " (VmHWM as it exited: the end-of-run metrics included)")
    pids = list(dict.fromkeys(p.pid for s in samples for p in s.procs))  # in order of appearance
    root = samples[0].procs[0].pid
    label = {pid: "bench" if pid == root else f"child {pid}" for pid in pids}
    print(f"{'t, s':>8} {'load':>5} " + "  ".join(f"{'MB ' + label[pid]:>14} {'CPU %':>6}" for pid in pids))
    marks = sorted({min(len(samples) - 1, round(i * (len(samples) - 1) / 10)) for i in range(11)})
    last = None
    for i in marks:
        s = samples[i]
        now = {p.pid: p for p in s.procs}
        before = {p.pid: p for p in last.procs} if last is not None else {}
        cells = []
        for pid in pids:
            p, q = now.get(pid), before.get(pid)
            cpu = 100.0 * (p.cpu_s - q.cpu_s) / (s.t_s - last.t_s) if p and q and s.t_s > last.t_s else None
            cells.append(f"{'' if p is None else f'{p.rss_mb:.1f}':>14} {'' if cpu is None else f'{cpu:.1f}':>6}")
        print(f"{s.t_s:8.0f} {s.load_1min:5.2f} " + "  ".join(cells))
        last = s
    total = 0.0
    for pid in pids:
        seen = [(s.t_s, next(p for p in s.procs if p.pid == pid)) for s in samples if any(p.pid == pid for p in s.procs)]
        (t0, first), (t1, final) = seen[0], seen[-1]
        used = final.cpu_s - first.cpu_s
        total += final.cpu_s
        share = f"{100.0 * used / (t1 - t0):.1f} % of one core" if t1 > t0 else "n/a"
        print(f"CPU, {label[pid]} (pid {pid}): {share} from {t0:.0f} s to {t1:.0f} s; {final.cpu_s:.1f} s in all")
    print(f"CPU of the whole tree: {total:.1f} s in {span:.0f} s of wall time ({100.0 * total / span:.1f} % of one core)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3600.0, help="the run's length, s [3600]")
    ap.add_argument("--profile", default="multistep", help="a built-in profile or a TOML file [multistep]")
    ap.add_argument("--interval", type=float, default=5.0, help="seconds between samples of the processes [5]")
    ap.add_argument("--config", default=None, help="bench.toml for the run (default: the built-in bench)")
    ap.add_argument("--telemetry-timeout-s", type=float, default=None,
                    help="write a bench.toml with this run.telemetry_timeout_s (overrides --config)")
    ap.add_argument("--output-dir", default=None, help="where the log goes (default: a new temporary folder)")
    ap.add_argument("--json", default=None, help="also write everything measured to this file")
    args = ap.parse_args()
    summary = soak(args)
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))
    report(summary, args.duration)
    if summary["exit_code"] not in (0, 1) and summary["stderr"]:
        print(f"bench said: {summary['stderr'].splitlines()[-1]}")
    sys.exit(summary["exit_code"] if summary["exit_code"] is not None and summary["exit_code"] >= 0 else 3)


if __name__ == "__main__":
    main()
