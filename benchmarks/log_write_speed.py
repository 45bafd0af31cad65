"""The log writer's CPU per telemetry sample: McapSink (bench/mcapwriter.py, the recorder's writer process)
turning batches of samples into protobuf messages and MCAP chunks, as a run's writer does.

    python benchmarks/log_write_speed.py [--samples 100000] [--baseline DIR] [--repeat 3]

Writes ``--samples`` EMA and as many load-simulator samples in batches of 50 (a fast run's batch),
a chunk closed every 0.1 s of device time, and prints the CPU time (best of ``--repeat``, each in a
fresh process). ``--baseline DIR``: the same with the code in DIR (e.g. ``git archive BASE | tar -x
-C DIR``), the two interleaved, and the ratio.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# one measurement, run in a fresh interpreter with the checkout under test first on the path; the
# controller is told the way the recorder tells it (a code without per-controller types ignores the item)
MEASURE = """
import sys, tempfile, time
from pathlib import Path
from bench.mcapwriter import McapSink
n = int(sys.argv[1])
ema = [(k, k * 1e-3, *[0.1 * k] * 8, 0, 1, 1.5, 2.5, 3.5, 4.5, 1_797_000_000_000_000_000 + k) for k in range(n)]
load = [(k, k * 1e-3, 1.0, 2.0, 3.0, 1_797_000_000_000_000_000 + k) for k in range(n)]
with tempfile.TemporaryDirectory() as tmp:
    sink = McapSink(Path(tmp) / "x.mcap", "benchmark")
    t = time.process_time()
    sink.write_batch({"other": [("controller", "pid")], "ema": [], "load": [], "frames": {}})
    for a in range(0, n, 50):
        sink.write_batch({"other": [], "ema": ema[a:a + 50], "load": load[a:a + 50], "frames": {}})
        if sink.chunk_span_s >= 0.1:
            sink.flush()
    sink.finish()
    print(time.process_time() - t)
"""


def measure(code: Path, samples: int) -> float:
    env = {**os.environ, "PYTHONPATH": str(code), "RERUN_ANALYTICS": "0"}
    out = subprocess.run([sys.executable, "-c", MEASURE, str(samples)], cwd=code, env=env, capture_output=True,
                         text=True, check=True)
    return float(out.stdout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--baseline", type=Path, default=None, help="a checkout of the code to compare against")
    args = ap.parse_args()
    codes = {"ours": ROOT}
    if args.baseline is not None:
        codes["baseline"] = args.baseline.resolve()
    cpu = {name: [] for name in codes}
    for _ in range(args.repeat):  # interleaved: a change in the machine's load falls on both alike
        for name, code in codes.items():
            cpu[name].append(measure(code, args.samples))
    for name, values in cpu.items():
        print(f"{name}: {min(values):.3f} s CPU for {args.samples} EMA + {args.samples} load samples"
              f" (best of {args.repeat}: {', '.join(f'{v:.3f}' for v in values)}),"
              f" {min(values) / (2 * args.samples) * 1e6:.2f} µs a sample")
    if "baseline" in cpu:
        print(f"ours / baseline = {min(cpu['ours']) / min(cpu['baseline']):.3f} (CPU, best against best)")


if __name__ == "__main__":
    main()
