"""Test helper: the virtual bench and the host's clients on one of the two transports, and a clean teardown."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

from drivers.can_transport import CanTransport
from drivers.ema import EmaClient
from drivers.link import Link
from drivers.loadsim import LoadSimClient
from drivers.pty import open_pty
from drivers.serial_transport import SerialTransport
from sim_backend.virtual_bench import VirtualBench

TRANSPORTS = ("can", "serial")
_channels = itertools.count()


@dataclass
class Wire:
    kind: str
    bench: VirtualBench
    ema: EmaClient
    load: LoadSimClient
    closers: list = field(default_factory=list)

    def close(self) -> None:
        self.ema.close()
        self.load.close()
        for close in self.closers:
            close()
        self.bench.close()


def make_wire(kind: str, *, realtime: bool = False, rig=None, timeout_s: float = 1.0) -> Wire:
    if kind == "can":
        channel = f"test-{next(_channels)}"
        bench = VirtualBench(CanTransport("virtual", channel), None, rig, realtime=realtime)
        link = Link(CanTransport("virtual", channel, rx_queue_size=4000))
        wire = Wire(kind, bench, EmaClient(link, timeout_s=timeout_s), LoadSimClient(link, timeout_s=timeout_s))
        wire.closers.append(link.close)
        return wire
    ema_pty, load_pty = open_pty(), open_pty()
    bench = VirtualBench(SerialTransport(ema_pty), SerialTransport(load_pty), rig, realtime=realtime)
    ema = EmaClient(SerialTransport(ema_pty.slave_path), timeout_s=timeout_s)
    load = LoadSimClient(SerialTransport(load_pty.slave_path), timeout_s=timeout_s)
    return Wire(kind, bench, ema, load)
