"""``bench sim-device``: the virtual EMA and load simulator as a process of their own, on a chosen transport.

Other programs (a second ``bench``, a CAN tool, a test) then reach them through a real python-can
interface driver or a real serial port, exactly as they would reach the bench's devices.
"""

from __future__ import annotations

import signal
import threading

import click

from drivers.resources import TransportSpec, open_transport
from sim_backend.params import SimParams, parse_assignments

from ..errors import BenchError
from .options import transport_options


@click.command("sim-device")
@transport_options("ema", "EMA")
@transport_options("load", "load simulator")
@click.option("--realtime/--fast", default=True, show_default=True,
              help="Pace the simulation to the wall clock, or run it as fast as possible.")
@click.option("--set", "assignments", multiple=True, metavar="NAME=VALUE", help="Override a simulated-hardware parameter.")
def sim_device(ema_transport: TransportSpec | None, load_transport: TransportSpec | None, realtime: bool,
               assignments: tuple[str, ...]) -> None:
    """Run the virtual devices until Ctrl-C or SIGTERM.

    The EMA defaults to python-can's virtual interface (useful only inside one process: give a real
    interface, e.g. --ema-interface slcan --ema-channel /dev/pts/3). Without --load-* options the
    load simulator shares the EMA's CAN bus.
    """
    from sim_backend.virtual_bench import VirtualBench

    rig = SimParams().with_overrides(parse_assignments(assignments))
    ema_spec = ema_transport or TransportSpec()
    if load_transport is None and ema_spec.kind == "serial":
        raise BenchError("the EMA is on a serial line, which carries one device; give the load simulator's with --load-serial or --load-interface")
    ema_t = open_transport(ema_spec)
    try:
        shared = load_transport is None or load_transport.same_medium(ema_spec)
        load_t = None if shared else open_transport(load_transport)
    except BaseException:
        ema_t.shutdown()
        raise
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with VirtualBench(ema_t, load_t, rig, realtime=realtime):
        where = "the same bus" if shared else load_transport.describe()
        click.echo(f"sim-device: EMA on {ema_spec.describe()}, load simulator on {where}"
                   f" ({'real time' if realtime else 'as fast as possible'}); Ctrl-C to stop", err=True)
        while not stop.wait(0.2):
            pass
    click.echo("sim-device: stopped", err=True)
