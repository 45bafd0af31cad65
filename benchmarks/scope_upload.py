"""The scope's upload after a run: wall time per medium, against the time its frames take on the wire.

    python benchmarks/scope_upload.py [--repeat 3]

A full buffer (4 channels x 4096 int16 samples, 9 blocks) is captured by the virtual EMA and uploaded
by bench/scope.py over the serial envelope (a pty) and over the in-process CAN bus; also the cost of
the run itself with and without a capture (the virtual EMA then logs every current-loop period).
Printed side by side: the upload's wall time, the frames it takes, the time those frames occupy a
921 600 Bd line or a 1 Mbit/s bus, and the ratio of the two: below 1, the host and the device keep up
with more than the medium carries (a pty and the in-process bus have no speed of their own), so on a
real line or bus the medium sets the pace; above 1, the software does.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from bench.config import load_config
from bench.devices import open_devices
from bench.recorder import Recorder
from bench.runner import Runner
from profiles import model
from sim_backend.params import SimParams

TABLE = {"channels": ["i_q_a", "i_d_a", "u_q_v", "u_d_v"], "length_samples": 4096}
SERIAL_BITS_PER_FRAME = 14 * 10  # an 8-byte frame in the envelope: COBS(2 id + 8 data + 2 CRC) + 0x00, 8N1
CAN_BITS_PER_FRAME = 135  # a classic 8-byte base frame, worst-case stuffing, with the interframe space


def one_run(transport: str, table: dict | None) -> tuple[float, float, dict]:
    """(run wall s, upload wall s, the run's scope summary)."""
    with tempfile.TemporaryDirectory() as tmp:
        overrides = {"backend.realtime": False, "run.output_dir": tmp}
        if transport == "can":
            overrides["ema.transport"] = "can"
        config = load_config(None, env={}, overrides=overrides)
        recorder = Recorder(os.path.join(tmp, "run.mcap"))
        devices = open_devices(config)
        runner = Runner(devices, config, recorder)
        collect = runner._collect_scope
        spent = {}

        def timed():
            t0 = time.perf_counter()
            try:
                return collect()
            finally:
                spent["upload"] = time.perf_counter() - t0

        runner._collect_scope = timed
        try:
            t0 = time.perf_counter()
            result = runner.run(model.load("step").with_duration(0.5).with_scope(table), SimParams())
            wall = time.perf_counter() - t0
        finally:
            devices.close()
            recorder.close()
    return wall - spent.get("upload", 0.0), spent.get("upload", 0.0), result.scope


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    frames = 0
    print(f"{'medium':8} {'upload s':>9} {'frames':>7} {'wire s':>7} {'ratio':>6}   {'run s, scope':>12} {'no scope':>9}")
    for transport in ("serial", "can"):
        uploads, runs, plain = [], [], []
        for _ in range(args.repeat):
            run_s, upload_s, summary = one_run(transport, TABLE)
            assert summary.get("error") is None and summary["samples"] == 4096, summary
            uploads.append(upload_s)
            runs.append(run_s)
            plain.append(one_run(transport, None)[0])
        # each block (48-byte header + data): a first frame (6 bytes), consecutive frames of 7, and a
        # flow-control frame after the first frame and after every 16 consecutive frames
        block_bytes = [48 + 2 * 4 * n for n in (500,) * 8 + (96,)]
        frames = sum(1 + -(-(b - 6) // 7) + -(-(-(-(b - 6) // 7)) // 16) for b in block_bytes)
        bits = SERIAL_BITS_PER_FRAME if transport == "serial" else CAN_BITS_PER_FRAME
        rate = 921_600 if transport == "serial" else 1_000_000
        wire_s = frames * bits / rate
        best = min(uploads)
        print(f"{transport:8} {best:9.3f} {frames:7d} {wire_s:7.3f} {best / wire_s:6.2f}   {min(runs):12.3f}"
              f" {min(plain):9.3f}")


if __name__ == "__main__":
    main()
