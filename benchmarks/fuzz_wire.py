"""The adversary's campaign against the wire: a million frames and byte streams, seeded, with an oracle.

Four targets, each with what it must hold:

- the serial deframer, fed byte streams of good frames mixed with flipped bits, garbage, frames of
  lengths or IDs the catalogue does not define (with a valid CRC), and arbitrary chunking: never an
  exception; every frame out is one the catalogue defines, with its defined length; a good frame
  sent after a delimiter always comes through (resynchronisation);
- the codec, fed random (ID, data) frames and random values to encode: only CodecError;
- the CAN transport, fed random python-can messages (standard, extended, error, remote, FD lengths):
  never an exception, and only standard IDs (or extended ones the catalogue defines) come through;
- the host clients and the virtual devices behind a real Link, fed random catalogue frames: no
  handler error on a device, only DriverError on a client, and both still answer afterwards.

    python benchmarks/fuzz_wire.py [--inputs 1000000] [--seed 1]

prints inputs, rate and findings per target; tests/test_fuzz_wire.py runs a small share in CI.
"""

from __future__ import annotations

import argparse
import random
import time
from dataclasses import dataclass, field

import can

from drivers import catalogue
from drivers.can_transport import CanTransport
from drivers.errors import CodecError, DriverError
from drivers.framing import Deframer, encode_frame
from drivers.link import default_codec


@dataclass
class Tally:
    target: str
    inputs: int = 0
    seconds: float = 0.0
    findings: list[str] = field(default_factory=list)

    def find(self, text: str) -> None:
        if len(self.findings) < 20:
            self.findings.append(text)


LENGTHS = catalogue.frame_lengths()
IDS = sorted(LENGTHS)


def _good(rng: random.Random) -> tuple[int, bytes]:
    fid = rng.choice(IDS)
    return fid, rng.randbytes(LENGTHS[fid])


def _bad_packet(rng: random.Random) -> bytes:
    """A packet the deframer must refuse: a CRC-valid frame of a wrong length or an unknown ID, or damage."""
    fid, data = _good(rng)
    kind = rng.randrange(5)
    if kind == 0:
        return encode_frame(fid, data + rng.randbytes(rng.randint(1, 3)))  # 9-11 bytes: longer than defined
    if kind == 1 and data:
        return encode_frame(fid, data[:rng.randrange(len(data))])  # shorter than defined
    if kind == 2:
        unknown = rng.choice([i for i in range(0x800) if i not in LENGTHS])
        return encode_frame(unknown, rng.randbytes(rng.randint(0, 8)))
    if kind == 3:
        packet = bytearray(encode_frame(fid, data))
        packet[rng.randrange(len(packet) - 1)] ^= 1 << rng.randrange(8)
        return bytes(packet)
    return rng.randbytes(rng.randint(1, 40))  # garbage, perhaps with delimiters of its own


def fuzz_deframer(rng: random.Random, n: int) -> Tally:
    tally = Tally("deframer")
    start = time.perf_counter()
    deframer = Deframer()
    while tally.inputs < n:
        pieces, sent = [], []
        for _ in range(rng.randint(1, 50)):
            if rng.random() < 0.5:
                fid, data = _good(rng)
                pieces.append(encode_frame(fid, data))
                sent.append((fid, data))
            else:
                pieces.append(_bad_packet(rng))
        # a good frame after a delimiter must always come through, whatever came before
        probe = _good(rng)
        pieces.append(b"\x00" + encode_frame(*probe))
        stream = b"".join(pieces)
        out = []
        i = 0
        try:
            while i < len(stream):
                step = rng.choice([1, 2, 7, 64, 4096])
                out += deframer.feed(stream[i:i + step])
                i += step
            deframer.take_errors()
        except Exception as err:  # noqa: BLE001 - the oracle: anything at all is a finding
            tally.find(f"{type(err).__name__}: {err} on {stream[:80].hex()}")
            deframer = Deframer()
            out = []
        tally.inputs += len(pieces)
        for fid, data in out:
            if LENGTHS.get(fid) != len(data):
                tally.find(f"passed 0x{fid:X} with {len(data)} bytes")
        if out and out[-1] != probe or not out:
            tally.find(f"did not resynchronise: the probe 0x{probe[0]:X} was lost after {stream[:60].hex()}")
    tally.seconds = time.perf_counter() - start
    return tally


def fuzz_codec(rng: random.Random, n: int) -> Tally:
    tally = Tally("codec")
    codec = default_codec()
    start = time.perf_counter()
    specials = [0.0, -0.0, float("nan"), float("inf"), -float("inf"), 1e39, -1e39, 2**64, -(2**64), "x", None, 1j]
    for k in range(n):
        if k % 2:
            fid = rng.choice(IDS) if rng.random() < 0.9 else rng.randrange(0x800)
            data = rng.randbytes(rng.choice([0, 1, LENGTHS.get(fid, 8), 8, 9, 64]))
            try:
                codec.decode(fid, data)
            except CodecError:
                pass
            except Exception as err:  # noqa: BLE001
                tally.find(f"decode 0x{fid:X} {data.hex()}: {type(err).__name__}: {err}")
        else:
            message = rng.choice(codec.messages)
            values = [rng.choice(specials) if rng.random() < 0.2 else rng.uniform(-1e12, 1e12)
                      for _ in message.signal_names]
            if rng.random() < 0.05:
                values = values[:-1]
            try:
                data = message.encode(values)
                if len(data) != message.length:
                    tally.find(f"encode {message.name}: {len(data)} bytes, not {message.length}")
            except CodecError:
                pass
            except Exception as err:  # noqa: BLE001
                tally.find(f"encode {message.name} {values!r}: {type(err).__name__}: {err}")
        tally.inputs += 1
    tally.seconds = time.perf_counter() - start
    return tally


class _ScriptedBus(can.BusABC):
    def __init__(self, messages, **kwargs):
        super().__init__(channel="fuzz", **kwargs)
        self.queue = messages
        self.i = 0

    def _recv_internal(self, timeout):
        if self.i < len(self.queue):
            self.i += 1
            return self.queue[self.i - 1], False
        return None, False

    def send(self, msg, timeout=None):
        pass


def _random_message(rng: random.Random) -> can.Message:
    extended = rng.random() < 0.3
    fid = rng.randrange(1 << 29) if extended and rng.random() < 0.5 else rng.choice(IDS + [0x7FF, 0x333])
    fd = rng.random() < 0.1
    n = rng.choice([0, 8, 12, 64]) if fd else rng.randint(0, 8)
    return can.Message(arbitration_id=fid, data=rng.randbytes(n), is_extended_id=extended, is_fd=fd,
                       is_error_frame=rng.random() < 0.05, is_remote_frame=rng.random() < 0.05 and not fd,
                       check=False)


def fuzz_can(rng: random.Random, n: int) -> Tally:
    tally = Tally("can transport")
    extended_ok = catalogue.extended_ids()
    start = time.perf_counter()
    while tally.inputs < n:
        batch = [_random_message(rng) for _ in range(min(5000, n - tally.inputs))]
        transport = CanTransport(bus=_ScriptedBus(batch))
        passed = 0
        try:
            while True:
                frame = transport._recv_internal(0.0)
                if frame is None and transport.bus.i >= len(batch):
                    break
                if frame is not None:
                    passed += 1
        except Exception as err:  # noqa: BLE001
            tally.find(f"{type(err).__name__}: {err}")
        finally:
            transport.shutdown()
        should = sum(1 for m in batch if not m.is_error_frame and not m.is_remote_frame
                     and (not m.is_extended_id or m.arbitration_id in extended_ok))
        if passed != should:
            tally.find(f"{passed} frames passed, {should} should have")
        if transport.ignored_frames != sum(1 for m in batch if m.is_extended_id and not m.is_error_frame
                                           and not m.is_remote_frame and m.arbitration_id not in extended_ok):
            tally.find(f"ignored_frames {transport.ignored_frames} does not count the extended IDs")
        tally.inputs += len(batch)
    tally.seconds = time.perf_counter() - start
    return tally


def fuzz_clients(rng: random.Random, n: int, kind: str = "can") -> Tally:
    """Random catalogue frames onto a live wire: the host clients and the virtual devices behind it."""
    from drivers.catalogue import State

    make_wire = _wire_helpers().make_wire

    tally = Tally(f"clients ({kind})")
    start = time.perf_counter()
    w = make_wire(kind)
    try:
        w.ema.connect()
        w.load.connect()
        skip = {catalogue.frame_id(m) for m in ("ABORT", "START", "EMA_PARAM_WRITE", "LOAD_PARAM_WRITE")}
        host = [w.ema.link.transport] if kind == "can" else [w.ema.link.transport, w.load.link.transport]
        ids = [i for i in IDS if i not in skip] + [0x7FF, 0x333]
        while tally.inputs < n:
            fid = rng.choice(ids)
            data = rng.randbytes(rng.choice([LENGTHS.get(fid, 8)] * 3 + [0, 3, 8]))
            for t in host:
                try:
                    t.send(fid, data)
                except DriverError:
                    pass
            tally.inputs += 1
            if tally.inputs % 2000 == 0:
                time.sleep(0.05)  # let the devices drain their queues, as a real bus would pace them
        time.sleep(0.5)
        for device in (w.bench.ema, w.bench.load_sim):
            if device.link.handler_errors:
                tally.find(f"device handler errors: {device.link.handler_errors[:3]!r}")
        for client in (w.ema, w.load):
            bad = [e for e in client.link.handler_errors if not isinstance(e, DriverError)]
            if bad:
                tally.find(f"client handler errors: {bad[:3]!r}")
        try:
            w.ema.connect()
            w.load.connect()
            w.ema.wait_for_status(lambda s: s.state in (State.IDLE, State.FAULT, State.SAFE, State.ARMED))
        except DriverError as err:
            tally.find(f"a device stopped answering: {err}")
    finally:
        w.close()
    tally.seconds = time.perf_counter() - start
    return tally


def _wire_helpers():
    """The tests' own virtual bench and clients (tests/wire_helpers.py), not a second copy."""
    import importlib.util
    import sys
    from pathlib import Path

    if "wire_helpers" not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            "wire_helpers", Path(__file__).resolve().parent.parent / "tests" / "wire_helpers.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules["wire_helpers"] = module  # its dataclasses look their module up by name
        spec.loader.exec_module(module)
    return sys.modules["wire_helpers"]


def campaign(n_inputs: int, seed: int) -> list[Tally]:
    rng = random.Random(seed)
    shares = {"deframer": 0.4, "codec": 0.4, "can": 0.16, "clients": 0.04}
    return [
        fuzz_deframer(rng, int(n_inputs * shares["deframer"])),
        fuzz_codec(rng, int(n_inputs * shares["codec"])),
        fuzz_can(rng, int(n_inputs * shares["can"])),
        fuzz_clients(rng, int(n_inputs * shares["clients"]) // 2, "can"),
        fuzz_clients(rng, int(n_inputs * shares["clients"]) // 2, "serial"),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--inputs", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    tallies = campaign(args.inputs, args.seed)
    print(f"{'target':18} {'inputs':>9} {'seconds':>8} {'inputs/s':>9} {'findings':>9}")
    for t in tallies:
        print(f"{t.target:18} {t.inputs:9d} {t.seconds:8.1f} {t.inputs / t.seconds:9.0f} {len(t.findings):9d}")
    print(f"total inputs: {sum(t.inputs for t in tallies)} (seed {args.seed})")
    for t in tallies:
        for f in t.findings:
            print(f"  - [{t.target}] {f}")


if __name__ == "__main__":
    main()
