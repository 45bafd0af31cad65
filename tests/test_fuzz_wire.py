"""A small share of benchmarks/fuzz_wire.py in CI, and proof that its oracle sees what it looks for."""

import importlib.util
import random
import sys
from pathlib import Path

import pytest

from drivers.framing import Deframer

_spec = importlib.util.spec_from_file_location(
    "fuzz_wire", Path(__file__).resolve().parent.parent / "benchmarks" / "fuzz_wire.py")
fuzz = importlib.util.module_from_spec(_spec)
sys.modules["fuzz_wire"] = fuzz  # its dataclasses look their module up by name
_spec.loader.exec_module(fuzz)


@pytest.mark.parametrize("target, n", [("deframer", 20_000), ("codec", 20_000), ("can", 10_000)])
def test_the_wire_holds_under_fuzzing(target, n):
    tally = getattr(fuzz, f"fuzz_{target}")(random.Random(11), n)
    assert tally.inputs >= n and tally.findings == []


@pytest.mark.parametrize("kind", ["can", "serial"])
def test_clients_and_devices_hold_under_random_frames(kind):
    tally = fuzz.fuzz_clients(random.Random(12), 1500, kind)
    assert tally.findings == []


def test_the_oracle_finds_a_deframer_that_passes_undefined_lengths(monkeypatch):
    class Lenient(Deframer):
        def _unpack(self, packet):
            from cobs import cobs

            try:  # damage is refused as the real deframer refuses it: only the length check is left out
                body = cobs.decode(packet)
            except cobs.DecodeError:
                return None
            return (body[0] | body[1] << 8, bytes(body[2:-2])) if len(body) >= 4 else None

    monkeypatch.setattr(fuzz, "Deframer", Lenient)
    tally = fuzz.fuzz_deframer(random.Random(3), 2000)
    assert any("passed 0x" in f for f in tally.findings)
