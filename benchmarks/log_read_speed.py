"""Reading a run's telemetry back: chunk by chunk into columns (bench/pbcolumns.py) against message by
message through protobuf (the path every other topic takes), on the same file.

    python benchmarks/log_read_speed.py [--minutes 10] [--mcap RUN.mcap]

Prints the CPU time of each (best of 3, in this process, after one read to warm the caches) and the
ratio, and checks that both give the same arrays bit for bit. Without ``--mcap`` a run of ``--minutes``
is made first with ``bench run step --fast``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import mcaplog

TELEMETRY = {"/ema/telemetry", "/load_sim/telemetry"}
OTHERS = {"/events", "/metrics"}


def cpu_s(fn) -> float:
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def make_run(minutes: float, folder: str) -> str:
    env = {**os.environ, "RERUN_ANALYTICS": "0", "EMA_BENCH_RUN_TELEMETRY_TIMEOUT_S": "2"}
    out = subprocess.run([sys.executable, "-m", "bench", "run", "step", "--duration", str(60 * minutes), "--fast",
                          "--json", "--output-dir", folder], capture_output=True, text=True, env=env)
    result = json.loads(out.stdout)
    if result["end_cause"] != "complete":
        sys.exit(f"error: the benchmark's run ended '{result['end_cause']}' ({result['detail']})")
    return result["mcap"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--mcap", default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = args.mcap or make_run(args.minutes, tmp)

        def by_columns():
            return mcaplog.read(path, topics=OTHERS, columns=TELEMETRY)

        def by_messages():
            log = mcaplog.read(path, topics=OTHERS | TELEMETRY)
            return log, {t: log.telemetry(t) for t in TELEMETRY}

        a, (_, arrays) = by_columns(), by_messages()
        for topic in TELEMETRY:
            x, y = a.telemetry(topic), arrays[topic]
            assert list(x) == list(y) and all(np.array_equal(x[k], y[k], equal_nan=True) for k in x), topic
        samples = sum(len(a.telemetry(t)["t_s"]) for t in TELEMETRY)
        columns = min(cpu_s(by_columns) for _ in range(3))
        messages = min(cpu_s(by_messages) for _ in range(3))
        print(f"{Path(path).stat().st_size / 2**20:.1f} MiB log, {samples} telemetry messages: columns {columns:.2f} s CPU,"
              f" messages {messages:.2f} s CPU (ratio {messages / columns:.1f}x); the same arrays")


if __name__ == "__main__":
    main()
