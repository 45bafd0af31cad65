"""Both virtual devices on their transports, coupled to one simulated flap: the simulation backend's bench.

The EMA and the load simulator each attach to a transport as the real devices would; given one
transport, they share it (one CAN bus). ``bench sim-device`` runs this in a process of its own,
which is where ``bench run`` puts it on the simulation backend (bench/device_process.py).
"""

from __future__ import annotations

from drivers.catalogue import State
from drivers.link import Link
from drivers.transport import Transport

from .faults import FaultPlan
from .params import SimParams
from .virtual_ema import VirtualEma
from .virtual_loadsim import VirtualLoadSim


class VirtualBench:
    def __init__(self, ema_transport: Transport, load_transport: Transport | None = None,
                 rig: SimParams | None = None, *, realtime: bool = False, faults: FaultPlan | None = None,
                 bench_pid: int | None = None):
        """``faults``: a plan the EMA's clock carries out (sim_backend/faults.py); ``bench_pid``: the bench's
        process, when it is not this one (the ``kill`` fault's target)."""
        self.links = [Link(ema_transport, local_echo=load_transport is None)]
        if load_transport is not None:
            self.links.append(Link(load_transport))
        self.load_sim = VirtualLoadSim(self.links[-1])
        self.ema = VirtualEma(self.links[0], rig, realtime=realtime, load_sim=self.load_sim, faults=faults)
        self.ema.bench_pid = bench_pid

    def moving(self) -> bool:
        """Either device armed, running or stopping: not safe yet."""
        return any(d.state in (State.ARMED, State.RUNNING, State.STOPPING) for d in (self.ema, self.load_sim))

    def close(self) -> None:
        """Stop both devices and close their transports; twice is harmless."""
        self.ema.close()
        self.load_sim.close()
        for link in self.links:
            link.close()

    def __enter__(self) -> "VirtualBench":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
