"""The devices of a run, however they are reached: the simulation backend's virtual devices (in a
process of their own, ``backend.devices = "process"``, the default; or on threads of this one,
"thread"), or real ones (or a ``bench sim-device`` started by hand) on the configured transports.

The runner sees only the two clients; it never knows which backend is behind them.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from drivers.ema import EmaClient
from drivers.link import Link
from drivers.loadsim import LoadSimClient
from drivers.pty import PtyPort, open_pty
from drivers.resources import open_transport
from drivers.serial_transport import SerialTransport

from .config import PTY, BenchConfig
from .device_process import DeviceProcess
from .errors import BenchError

if TYPE_CHECKING:  # the simulation backend is imported only to start virtual devices: never on the bench
    from sim_backend.params import SimParams

HOST_QUEUE_FRAMES = 20_000  # the host's receive queue on the in-process bus: back-pressure, bounded memory


@dataclass
class Devices:
    ema: EmaClient
    load: LoadSimClient
    links: dict[str, Link]  # bus label -> link (one link when both devices share a bus)
    virtual: object | None = None  # the VirtualBench of the simulation backend, when it runs on threads here
    process: DeviceProcess | None = None  # the simulation backend's devices in a process of their own
    _ptys: list[PtyPort] = field(default_factory=list)
    _closer: threading.Thread | None = field(default=None, repr=False)
    _closer_error: BaseException | None = field(default=None, repr=False)

    def describe(self) -> dict[str, str]:
        """Where the devices are, for the log: the backend's and each link's medium."""
        where = {name: link.name for name, link in self.links.items()}
        if self.process is not None:
            where["devices"] = f"virtual, in process {self.process.pid} (bench sim-device)"
        elif self.virtual is not None:
            where["devices"] = "virtual, on threads of the bench's process"
        return where

    def close(self, wait: bool = True) -> None:
        """Clients, links, virtual devices, the devices' process, pseudo-terminals; each once, twice is harmless.

        ``wait=False``, for the end of a run whose devices were stopped over the wire and are safe: the clients
        now (their heartbeat ends), the rest on a thread of its own while the caller closes its log and indexes
        the run (each link's reader takes up to a read timeout to see it is told to stop); :meth:`reap` then
        waits for it and for the devices' process. The links close before the devices' process is told to
        stop, so that none of their readers sees its line hang up."""
        self.ema.close()
        self.load.close()
        if self._closer is None:
            self._closer = threading.Thread(target=self._let_go, name="devices closing", daemon=True)
            self._closer.start()
        if wait:
            self.reap()

    def reap(self) -> None:
        """Until what :meth:`close` let go of is closed and the devices' process has ended (reaped, its exit
        status collected); closes first if that was not done. Twice is harmless."""
        if self._closer is None:
            self.close(wait=False)
        self._closer.join()
        if self.process is not None:
            self.process.close()
        error, self._closer_error = self._closer_error, None
        if error is not None:
            raise error

    def _let_go(self) -> None:
        """The closing thread: every part closed even if one fails; the first failure is raised again by reap."""
        failed: list[BaseException] = []
        closers = [threading.Thread(target=_closing, args=(link.close, failed), name=f"closing {link.name}", daemon=True)
                   for link in self.links.values()]
        for closer in closers:  # side by side: each waits up to its reader's timeout, once rather than in turn
            closer.start()
        for closer in closers:
            closer.join()
        rest = [self.virtual.close] if self.virtual is not None else []
        rest += [self.process.stop] if self.process is not None else []
        for step in rest + [pty.close for pty in self._ptys]:
            _closing(step, failed)
        self._closer_error = failed[0] if failed else None


def _closing(close, failed: list[BaseException]) -> None:
    try:
        close()
    except BaseException as err:  # noqa: BLE001  (raised again by Devices.reap, on the caller's thread)
        failed.append(err)


def open_devices(config: BenchConfig, rig: SimParams | None = None, timeout_s: float = 1.0,
                 faults=None, process: DeviceProcess | None = None) -> Devices:
    """Open the transports (and, for the simulation backend, start the virtual devices on them).
    ``faults``: a fault plan (sim_backend/faults.py) the virtual devices carry out; simulation only.
    ``process``: the devices' process, if the caller started it early (bench/device_process.py: start);
    the devices then own it."""
    if faults is not None and not config.simulation:
        raise BenchError("--inject is for the simulation backend only: faults are not injected into real devices")
    specs = {"ema": config.transport("ema"), "load_sim": config.transport("load_sim")}
    shared = specs["ema"].same_medium(specs["load_sim"])
    opened: list = []
    try:
        if config.simulation and _own_process(config, faults):
            return _device_process(config, specs, shared, rig, timeout_s, opened, faults, process)
        if process is not None:  # started early, not wanted after all
            process.close()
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
            from drivers.can_transport import CanTransport  # python-can: for a CAN bus only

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
                   links, virtual, _ptys=ptys)


def _own_process(config: BenchConfig, faults) -> bool:
    """The devices in a process of their own, unless configured on threads here or a fault plan disturbs the
    load simulator's CAN bus (error frames, bus-off: python-can's in-process bus is the simulated medium that
    carries them)."""
    return config["backend.devices"] == "process" and not (faults is not None and faults.needs_can)


def _device_process(config, specs, shared, rig, timeout_s, opened, faults=None, process=None) -> Devices:
    """``bench sim-device`` on one pseudo-terminal per device (one for both when they share a CAN bus, which
    the line then stands for: python-can's virtual bus does not cross processes), the same framing as the
    EMA's default serial line. ``process``: the one the run started early (device_process.start), if any."""
    names = ["ema"] if shared else ["ema", "load_sim"]
    started_early = process is not None
    if process is None:
        process = DeviceProcess(names, rig, realtime=config["backend.realtime"], fault_plan=_plan_file(faults))
    opened.append(_ProcessCloser(process))
    if started_early and (faults is not None or not process.serves(names, config["backend.realtime"], rig)):
        raise BenchError("the devices' process was started for another run (its lines, pacing, hardware or faults)")
    await_process(process)
    host_side = {}
    for name in names:
        baudrate = specs[name].baudrate if specs[name].kind == "serial" else 921_600
        host_side[name] = SerialTransport(process.host_ends[name], baudrate=baudrate)
        opened.append(host_side[name])
    links = {name: Link(t) for name, t in host_side.items()}
    load_link = links["ema"] if shared else links["load_sim"]
    return Devices(EmaClient(links["ema"], timeout_s=timeout_s), LoadSimClient(load_link, timeout_s=timeout_s),
                   links, process=process)


def await_process(process: DeviceProcess) -> None:
    """Until the devices' process is ready (at once if it is already), loading meanwhile this process's own
    compiled loops: numba's set-up here then runs beside the devices' on the other core, not after it."""
    if not process.ready:
        _load_wire_kernels()
        process.wait_ready()


def _load_wire_kernels() -> None:
    """The compiled loops of the host's block path (drivers/blockcodec.py, loaded by the clients otherwise) and
    the log writer's records (bench/pbencode.py: the writer, forked after this, has them loaded). Nothing of
    the simulation: that is the devices' process's. And the links' heartbeat loop (drivers/heartbeat.py)."""
    from drivers import blockcodec, heartbeat

    from . import pbencode

    blockcodec.kernels()
    pbencode.warm()
    heartbeat.prepare()


def _plan_file(faults) -> str | None:
    if faults is None:
        return None
    if faults.source and os.path.isfile(faults.source):
        return faults.source
    raise BenchError("a fault plan for the devices' own process must come from a file (--inject PLAN.toml)")


class _ProcessCloser:
    """The device process among the things to undo if opening the devices fails half-way."""

    def __init__(self, process: DeviceProcess):
        self.shutdown = process.close
