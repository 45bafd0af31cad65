"""The devices of a run, however they are reached: the simulation backend's virtual devices in this
process, or real ones (or ``bench sim-device`` in another process) on the configured transports.

The runner sees only the two clients; it never knows which backend is behind them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from drivers.can_transport import CanTransport
from drivers.ema import EmaClient
from drivers.link import Link
from drivers.loadsim import LoadSimClient
from drivers.pty import PtyPort, open_pty
from drivers.resources import open_transport
from drivers.serial_transport import SerialTransport

from .config import PTY, BenchConfig
from .errors import BenchError

if TYPE_CHECKING:  # the simulation backend is imported only to start virtual devices: never on the bench
    from sim_backend.params import SimParams

HOST_QUEUE_FRAMES = 20_000  # the host's receive queue on the in-process bus: back-pressure, bounded memory


@dataclass
class Devices:
    ema: EmaClient
    load: LoadSimClient
    links: dict[str, Link]  # bus label -> link (one link when both devices share a bus)
    virtual: object | None = None  # the VirtualBench of the simulation backend
    _ptys: list[PtyPort] = field(default_factory=list)

    def close(self) -> None:
        """Clients, links, virtual devices, pseudo-terminals; each once."""
        self.ema.close()
        self.load.close()
        for link in self.links.values():
            link.close()
        if self.virtual is not None:
            self.virtual.close()
        for pty in self._ptys:
            pty.close()


def open_devices(config: BenchConfig, rig: SimParams | None = None, timeout_s: float = 1.0,
                 faults=None) -> Devices:
    """Open the transports (and, for the simulation backend, start the virtual devices on them).
    ``faults``: a fault plan (sim_backend/faults.py) the virtual devices carry out; simulation only."""
    if faults is not None and not config.simulation:
        raise BenchError("--inject is for the simulation backend only: faults are not injected into real devices")
    specs = {"ema": config.transport("ema"), "load_sim": config.transport("load_sim")}
    shared = specs["ema"].same_medium(specs["load_sim"])
    opened: list = []
    try:
        if config.simulation:
            return _simulation(config, specs, shared, rig, timeout_s, opened, faults)
        ema_link = Link(open_transport(specs["ema"]))
        opened.append(ema_link)
        load_link = ema_link if shared else Link(open_transport(specs["load_sim"]))
        opened.append(load_link)
        links = {"ema": ema_link} if shared else {"ema": ema_link, "load_sim": load_link}
        return Devices(EmaClient(ema_link, timeout_s=timeout_s), LoadSimClient(load_link, timeout_s=timeout_s), links)
    except BaseException:
        for thing in reversed(opened):  # links close their transports; bare transports shut down
            (thing.close if isinstance(thing, Link) else thing.shutdown)()
        raise


def _simulation(config, specs, shared, rig, timeout_s, opened, faults=None) -> Devices:
    from sim_backend.virtual_bench import VirtualBench

    ptys: list[PtyPort] = []
    device_side, host_side = {}, {}
    for name, spec in specs.items():
        if name == "load_sim" and shared:
            continue
        if spec.kind == "can":
            device_side[name] = CanTransport("virtual", spec.channel)
            host_side[name] = CanTransport("virtual", spec.channel, rx_queue_size=HOST_QUEUE_FRAMES)
        else:
            assert spec.port == PTY
            pty = open_pty()
            ptys.append(pty)
            device_side[name] = SerialTransport(pty)
            host_side[name] = SerialTransport(pty.slave_path, baudrate=spec.baudrate)
        opened += [device_side[name], host_side[name]]
    virtual = VirtualBench(device_side["ema"], device_side.get("load_sim"), rig,
                           realtime=config["backend.realtime"], faults=faults)
    links = {name: Link(t) for name, t in host_side.items()}
    load_link = links["ema"] if shared else links["load_sim"]
    return Devices(EmaClient(links["ema"], timeout_s=timeout_s), LoadSimClient(load_link, timeout_s=timeout_s),
                   links, virtual, ptys)

