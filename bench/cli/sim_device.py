"""``bench sim-device``: the virtual EMA and load simulator as a process of their own, on a chosen transport.

Other programs (a second ``bench``, a CAN tool, a test) then reach them through a real python-can
interface driver or a real serial port, exactly as they would reach the bench's devices. ``bench run``
starts one itself on the simulation backend (bench/device_process.py: the hidden ``--managed`` and
``--pty-fd`` options are its side of that).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

import click

from drivers.resources import TransportSpec, open_transport
from sim_backend.params import SimParams, parse_assignments

from ..errors import BenchError
from .options import transport_options

SAFE_WAIT_S = 2.0  # the bench gone: how long its devices' watchdog may take to stop them (250 ms + ramp, and load)


@click.command("sim-device")
@transport_options("ema", "EMA")
@transport_options("load", "load simulator")
@click.option("--realtime/--fast", default=True, show_default=True,
              help="Pace the simulation to the wall clock, or run it as fast as possible.")
@click.option("--set", "assignments", multiple=True, metavar="NAME=VALUE", help="Override a simulated-hardware parameter.")
@click.option("--inject", "inject_path", type=click.Path(dir_okay=False), default=None, metavar="PLAN.toml",
              help="Carry out a fault plan on the virtual devices, run after run (docs/RELIABILITY.md).")
@click.option("--managed", is_flag=True, hidden=True,
              help="Started by bench run: 'ready' on stdout, stopped by stdin ('stop', or its end).")
@click.option("--pty-fd", "pty_fds", multiple=True, hidden=True, metavar="NAME=MASTER:SLAVE",
              help="A pseudo-terminal handed over by bench run (ema, load_sim).")
def sim_device(ema_transport: TransportSpec | None, load_transport: TransportSpec | None, realtime: bool,
               assignments: tuple[str, ...], inject_path: str | None, managed: bool, pty_fds: tuple[str, ...]) -> None:
    """Run the virtual devices until Ctrl-C or SIGTERM.

    The EMA defaults to python-can's virtual interface (useful only inside one process: give a real
    interface, e.g. --ema-interface slcan --ema-channel /dev/pts/3). Without --load-* options the
    load simulator shares the EMA's CAN bus.
    """
    from sim_backend import faults
    from sim_backend.virtual_bench import VirtualBench

    rig = SimParams().with_overrides(parse_assignments(assignments))
    plan = faults.load(inject_path) if inject_path is not None else None
    if managed:
        _managed(_handed_over(pty_fds), rig, realtime, plan)
        sys.stdout.flush()
        os._exit(0)  # the devices are closed: nothing else to tidy, and the interpreter's own teardown is slow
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
    with VirtualBench(ema_t, load_t, rig, realtime=realtime, faults=plan):
        where = "the same bus" if shared else load_transport.describe()
        click.echo(f"sim-device: EMA on {ema_spec.describe()}, load simulator on {where}"
                   f" ({'real time' if realtime else 'as fast as possible'}); Ctrl-C to stop", err=True)
        while not stop.wait(0.2):
            pass
    click.echo("sim-device: stopped", err=True)


def _handed_over(pty_fds: tuple[str, ...]) -> dict:
    """The pseudo-terminals' device ends that bench run passed down, as transports by device name."""
    from drivers.pty import PtyPort
    from drivers.serial_transport import SerialTransport

    out = {}
    for item in pty_fds:
        name, _, fds = item.partition("=")
        master, _, slave = fds.partition(":")
        if name not in ("ema", "load_sim") or not master.isdigit() or not slave.isdigit():
            raise BenchError(f"--pty-fd expects ema|load_sim=MASTER:SLAVE, but got '{item}'")
        out[name] = SerialTransport(PtyPort(int(master), int(slave), os.ttyname(int(slave))))
    if "ema" not in out:
        raise BenchError("--managed needs the EMA's pseudo-terminal (--pty-fd ema=MASTER:SLAVE)")
    return out


def _managed(transports: dict, rig: SimParams, realtime: bool, plan) -> None:
    """The devices of one bench run: ``ready`` on stdout once they answer; then until stdin says ``stop``.
    Its end without ``stop`` means the bench died: its heartbeat has stopped, so the devices' watchdog makes
    them safe; this waits for that (at most SAFE_WAIT_S), then ends, so no device process outlives its run.
    Told to stop with its devices safe (the bench stopped them over the wire), it ends at once: the caller
    ends the process without its teardown, and closing the devices would only wait for their threads."""
    from sim_backend.virtual_bench import VirtualBench

    from .. import priority

    # in real time the devices stand for computers of their own, which other work on the machine cannot starve:
    # the bench's scheduling (SCHED_RR, bench/priority.py), raised before their threads start so each inherits it;
    # as fast as possible they are busy all the time, and run at normal priority whatever their parent's
    with priority.realtime() if realtime else priority.normal():
        bench = VirtualBench(transports["ema"], transports.get("load_sim"), rig, realtime=realtime, faults=plan,
                             bench_pid=os.getppid())
        try:
            sys.stdout.write("ready\n")
            sys.stdout.flush()
            told = sys.stdin.readline().strip() == "stop"
            if not told:
                deadline = time.monotonic() + SAFE_WAIT_S
                while bench.moving() and time.monotonic() < deadline:
                    time.sleep(0.01)
            # the bench gone, or it told the devices' process to stop without stopping them: closed (halted) here;
            # told to stop with the devices safe, the process just ends (os._exit: its threads go with it)
            if not told or bench.moving():
                bench.close()
        except BaseException:
            bench.close()
            raise
    _say_cpu_time()


def _say_cpu_time() -> None:
    # the process's CPU clock, not os.times(): its 10 ms ticks give a forked child, which imports little, 0.00 s
    cpu_s = time.process_time()
    try:  # what the devices cost, for the bench's benchmarks (bench/device_process.py: cpu_s)
        sys.stdout.write(f"cpu_s {cpu_s:.6f}\n")
    except OSError:  # the bench is gone
        pass
