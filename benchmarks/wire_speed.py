"""How fast the host's end of the wire is: codec, ingest over the virtual bus and over a pty, and a whole run.

    python benchmarks/wire_speed.py [--frames 200000]

Prints, side by side in one run:
- the codec: our generated decode and encode against cantools' ``decode_message`` / ``encode_message``;
- host ingest (transport receive -> decode -> assembled samples), over python-can's virtual bus
  and over a pseudo-terminal, against python-can's own ``can.Logger`` writing a BLF file from the
  same virtual bus (receive -> write, no decoding);
- a whole run: the virtual EMA and load simulator, as fast as possible, received by the host.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can

from drivers import catalogue
from drivers.can_transport import CanTransport
from drivers.codec import Codec
from drivers.ema import EmaClient
from drivers.framing import encode_frame
from drivers.link import Link
from drivers.pty import open_pty
from drivers.serial_transport import SerialTransport


def telemetry_stream(n_frames: int) -> list[tuple[int, bytes]]:
    """A realistic EMA telemetry stream: frames A, B, C, D per sample, values moving."""
    codec = Codec(catalogue.database())
    a, b, c, d = (codec[n] for n in ("EMA_TLM_A", "EMA_TLM_B", "EMA_TLM_C", "EMA_TLM_D_PID"))
    frames = []
    for k in range(n_frames // 4):
        x = (k % 2000) * 1e-3
        frames += [
            (a.frame_id, a.encode((k & 0xFFFF, x, x + 0.01))),
            (b.frame_id, b.encode((k & 0xFF, 30 * x, 100 * x, 3 * x))),
            (c.frame_id, c.encode((k & 0xFF, 5 * x, 5 * x, 0.1 * x, 0, 0))),
            (d.frame_id, d.encode((k & 0xFF, 100 * x, -50 * x, 150 * x, 2 * x))),
        ]
    return frames


def bench_codec(frames) -> dict[str, float]:
    db = catalogue.database()
    codec = Codec(db)
    decoders = {fid: codec.by_id[fid].decode for fid, _ in frames[:4]}
    t = time.perf_counter()
    for fid, data in frames:
        decoders[fid](data)
    ours = len(frames) / (time.perf_counter() - t)
    sample = frames[: max(len(frames) // 10, 4)]
    t = time.perf_counter()
    for fid, data in sample:
        db.decode_message(fid, data, decode_choices=False)
    theirs = len(sample) / (time.perf_counter() - t)
    values = [(fid, codec.by_id[fid].decode(data)) for fid, data in sample]
    encoders = {fid: codec.by_id[fid].encode for fid, _ in frames[:4]}
    t = time.perf_counter()
    for fid, v in values:
        encoders[fid](v)
    ours_enc = len(values) / (time.perf_counter() - t)
    dicts = [(fid, codec.by_id[fid].decode_dict(data)) for fid, data in sample]
    t = time.perf_counter()
    for fid, v in dicts:
        db.encode_message(fid, v)
    theirs_enc = len(dicts) / (time.perf_counter() - t)
    return {"decode": ours, "cantools decode": theirs, "encode": ours_enc, "cantools encode": theirs_enc}


class _Counter:
    def __init__(self, n_samples):
        self.n = 0
        self.target = n_samples
        self.done = threading.Event()
        self.t_first = self.t_last = 0.0

    def __call__(self, sample):
        if self.n == 0:
            self.t_first = time.perf_counter()
        self.n += 1
        if self.n == self.target:
            self.t_last = time.perf_counter()
            self.done.set()


def bench_ingest_virtual(frames) -> float:
    """Frames already queued on the host's bus: time the host draining them into samples."""
    channel = f"bench-{os.getpid()}"
    tx = CanTransport("virtual", channel)
    link = Link(CanTransport("virtual", channel), autostart=False)  # the reader waits while the queue fills
    ema = EmaClient(link)
    counter = _Counter(len(frames) // 4)
    ema.add_sample_listener(counter)
    for fid, data in frames:
        tx.send(fid, data)
    t0 = time.perf_counter()
    link.start()
    counter.done.wait(120)
    elapsed = time.perf_counter() - t0
    ema.close()
    link.close()
    tx.shutdown()
    assert counter.n == len(frames) // 4 and ema.dropped_samples == 0, (counter.n, ema.dropped_samples)
    return len(frames) / elapsed


def bench_blf_logger(frames) -> float:
    """python-can's own recorder on the same kind of stream: Notifier -> can.Logger (BLF)."""
    channel = f"blf-{os.getpid()}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    for fid, data in frames:
        tx.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.blf"
        logger = can.Logger(str(path))
        t0 = time.perf_counter()
        notifier = can.Notifier(rx, [logger], timeout=0.01)
        while rx.queue.qsize():
            time.sleep(0.001)
        notifier.stop()  # stops (closes) the logger too
        elapsed = time.perf_counter() - t0
        n = sum(1 for _ in can.BLFReader(str(path)))
    tx.shutdown()
    rx.shutdown()
    assert n == len(frames), n
    return len(frames) / elapsed


def bench_ingest_pty(frames) -> float:
    """A separate process writes the byte stream into a pty; the host reads it through pyserial."""
    port = open_pty()
    stream = b"".join(encode_frame(fid, data) for fid, data in frames)
    with tempfile.NamedTemporaryFile(delete=False) as f:
        f.write(stream)
    link = Link(SerialTransport(port.slave_path))
    ema = EmaClient(link)
    counter = _Counter(len(frames) // 4)
    ema.add_sample_listener(counter)
    fd = port._fd
    os.set_blocking(fd, True)
    writer = subprocess.Popen(
        [sys.executable, "-c", f"import os;d=open({f.name!r},'rb').read();v=memoryview(d)\n"
         "while v: v=v[os.write(3, v[:65536]):]"],
        pass_fds=[fd],
    )
    counter.done.wait(120)
    writer.wait(30)
    rate = (counter.n * 4 - 4) / (counter.t_last - counter.t_first) if counter.t_last else float("nan")
    ema.close()
    link.close()
    port.close()
    os.unlink(f.name)
    assert counter.n == len(frames) // 4, counter.n
    return rate


def bench_whole_run(kind: str, duration_s: float) -> tuple[float, float]:
    """Virtual devices as fast as possible, both on ``kind`` (one CAN bus, or a pty each), a host
    receiving: (x real time, frames/s)."""
    from bench.config import load_config
    from bench.devices import open_devices
    from bench.upload import upload
    from drivers.catalogue import State
    from drivers.device import start_all
    from profiles.model import load
    from sim_backend.params import SimParams

    serial = {"load_sim.port": "pty"} if kind == "serial" else {}  # a fresh pseudo-terminal each
    config = load_config(None, env={}, overrides={"ema.transport": kind, "load_sim.transport": kind,
                                                  "backend.realtime": False, **serial})
    w = open_devices(config, timeout_s=5.0)
    try:
        w.ema.connect()
        w.load.connect()
        upload(w.ema, w.load, load("step").with_duration(duration_s), SimParams())
        n = [0]
        w.ema.add_sample_listener(lambda s: n.__setitem__(0, n[0] + 1))
        w.ema.arm(1)
        w.load.arm(1)
        t0 = time.perf_counter()
        start_all([w.ema, w.load], 1)
        w.ema.wait_for_state({State.SAFE}, timeout_s=600)
        while n[0] < duration_s * 1000 and time.perf_counter() - t0 < 600:
            time.sleep(0.001)
        elapsed = time.perf_counter() - t0
    finally:
        w.close()
    return duration_s / elapsed, 5 * duration_s * 1000 / elapsed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200_000)
    ap.add_argument("--run-s", type=float, default=10.0, help="simulated seconds for the whole-run figure")
    args = ap.parse_args()
    frames = telemetry_stream(args.frames)
    print(f"{len(frames)} EMA telemetry frames ({len(frames) // 4} samples), one core, Python {sys.version.split()[0]}")
    c = bench_codec(frames)
    print(f"codec decode : {c['decode']:>10,.0f} frames/s   cantools {c['cantools decode']:>9,.0f} frames/s"
          f"   ratio {c['decode'] / c['cantools decode']:.1f}x")
    print(f"codec encode : {c['encode']:>10,.0f} frames/s   cantools {c['cantools encode']:>9,.0f} frames/s"
          f"   ratio {c['encode'] / c['cantools encode']:.1f}x")
    v = bench_ingest_virtual(frames)
    blf = bench_blf_logger(frames)
    print(f"ingest virtual bus (recv -> decode -> samples): {v:>9,.0f} frames/s")
    print(f"can.Logger BLF, same virtual bus (recv -> file): {blf:>8,.0f} frames/s   ratio ingest/BLF {v / blf:.2f}x")
    p = bench_ingest_pty(frames)
    print(f"ingest pty (read -> deframe -> decode -> samples): {p:>7,.0f} frames/s")
    for kind in ("can", "serial"):
        rt, fps = bench_whole_run(kind, args.run_s)
        print(f"whole run over {kind:6s}: {args.run_s:g} s simulated at {rt:.1f}x real time ({fps:,.0f} frames/s to the host)")


if __name__ == "__main__":
    main()
