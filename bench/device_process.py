"""The simulation backend's devices in a process of their own: ``bench sim-device``, started and stopped by the run.

On a real bench the devices are other computers; here they are another process, joined to the bench
by pseudo-terminals, so that the simulation and the bench's reader, monitors and recorder do not
share one interpreter's lock (docs/PERFORMANCE.md, "bench run"). The bench opens the pseudo-terminals
and hands their device ends to the child; the child says ``ready`` on its stdout once its kernels
are loaded and its devices answer. Its stdin is the bench's lifeline: ``stop`` ends it at once, and
end of file without it (the bench was killed) lets the devices' heartbeat watchdog make them safe
before the child exits. The child runs in a session of its own, so Ctrl-C or a signal to the
bench's process group reaches only the bench, which then stops the devices over the wire.

The child is forked from the bench when the bench has no thread but its main one (as at a run's start,
where :func:`start` is called): it then has the bench's modules already, and skips an interpreter's start
and their imports (about 0.15 s of the run's start-up, docs/PERFORMANCE.md); it runs the same command,
``bench sim-device --managed``, through the same CLI, and leaves with ``os._exit``, so nothing of the
bench's (its exit handlers, its buffers) runs twice. With other threads running (a fork keeps none of
them, and any lock they hold stays held), or with ``EMA_BENCH_DEVICE_START=spawn``, it is a new
interpreter as before.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path

from drivers.pty import PtyPort, open_pty

from .errors import BenchError

READY = "ready"
STOP = "stop"
PROCESS_NAME = b"sim-device"  # a forked child's name (/proc/PID/comm, what top shows): its command line is the bench's
START_ENV = "EMA_BENCH_DEVICE_START"  # "spawn": always a new interpreter (else forked when the bench can be)
READY_TIMEOUT_S = 120.0  # a cold numba cache compiles the kernels first (about 10 s on a quiet machine)
EXIT_TIMEOUT_S = 5.0


def rig_assignments(rig) -> list[str]:
    """``--set NAME=VALUE`` for every simulated-hardware value that is not the default, exactly (repr)."""
    default = type(rig)()
    out = []
    for f in dataclasses.fields(rig):
        value = getattr(rig, f.name)
        if value != getattr(default, f.name):
            out += ["--set", f"{f.name}={value if isinstance(value, str) else repr(value)}"]
    return out


def start(config, rig=None) -> "DeviceProcess | None":
    """The devices' process of a simulation run on ``config``, started as early as the run knows its simulated
    hardware, so that it loads while the bench does (None when the devices run elsewhere)."""
    if not (config.simulation and config["backend.devices"] == "process"):
        return None
    if forkable():  # what both sides need, imported once before the fork rather than twice after it, side by side
        import numpy  # noqa: F401

        from drivers import link, serial_transport  # noqa: F401
    return DeviceProcess(device_lines(config), rig, realtime=config["backend.realtime"])


def device_lines(config) -> list[str]:
    """One pseudo-terminal per device, or one for both when they share a CAN bus (which the line then stands for)."""
    return ["ema"] if config.transport("ema").same_medium(config.transport("load_sim")) else ["ema", "load_sim"]


class DeviceProcess:
    """``bench sim-device`` on fresh pseudo-terminals, one per name in ``lines`` ("ema", and "load_sim" unless the
    load simulator shares the EMA's line): the child holds their device ends, ``host_ends`` are the paths for
    the bench's side. :meth:`wait_ready` before talking to it, :meth:`close` after."""

    def __init__(self, lines: list[str], rig=None, *, realtime: bool = False, fault_plan: str | None = None):
        self.realtime, self.fault_plan = realtime, fault_plan
        self.rig_args = rig_assignments(rig) if rig is not None else []
        ptys: dict[str, PtyPort] = {}
        try:
            for name in lines:
                ptys[name] = open_pty()
            self.host_ends = {name: pty.slave_path for name, pty in ptys.items()}
            self.proc = self._spawn(ptys)
        finally:
            for pty in ptys.values():  # the child holds the device ends now; the bench keeps none
                pty.close()
        self._stopped = self._closed = False
        self._ready = False
        self.cpu_s: float | None = None  # the child's CPU time (user + system), once it has ended

    def _spawn(self, ptys: dict[str, PtyPort]):
        args = ["sim-device", "--managed", "--realtime" if self.realtime else "--fast"]
        fds = []
        for name, pty in ptys.items():
            args += ["--pty-fd", f"{name}={pty.master_fd}:{pty.slave_fd}"]
            fds += [pty.master_fd, pty.slave_fd]
        args += self.rig_args
        if self.fault_plan is not None:
            args += ["--inject", self.fault_plan]
        if forkable():
            return _fork(args, fds)
        args = [sys.executable, "-m", "bench", *args]
        root = str(Path(__file__).resolve().parent.parent)  # the child runs this very code, installed or not
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
        return subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, pass_fds=fds, env=env,
                                text=True, start_new_session=True)

    def serves(self, lines: list[str], realtime: bool, rig=None) -> bool:
        """Started for a run of this shape (the lines, the pacing, the simulated hardware) and no fault plan."""
        rig_args = rig_assignments(rig) if rig is not None else []
        return (list(self.host_ends) == lines and self.realtime == realtime and self.rig_args == rig_args
                and self.fault_plan is None)

    @property
    def ready(self) -> bool:
        return self._ready

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Until the child says it is ready; a child that exits or stays silent is a BenchError, and is ended."""
        line: list[str] = []
        reader = threading.Thread(target=lambda: line.append(self.proc.stdout.readline()), daemon=True,
                                  name="device process ready")
        reader.start()
        reader.join(timeout_s)
        if line and line[0].strip() == READY:
            self._ready = True
            return
        self.close()
        if not line:
            raise BenchError(f"the virtual devices' process did not start within {timeout_s:g} s")
        raise BenchError(f"the virtual devices' process ended before it was ready (exit {self.proc.returncode},"
                         " its reason above); backend.devices = \"thread\" runs them in this process")

    def stop(self) -> None:
        """Tell the child to close its devices and end, without waiting for it (:meth:`close` waits); twice is
        harmless. A run's devices are safe by then: the bench stopped them over the wire."""
        if self._stopped:
            return
        self._stopped = True
        if not self._ready:  # still loading (the run refused, say, its profile): no device answered, none moved
            self.proc.kill()
        try:
            self.proc.stdin.write(STOP + "\n")
            self.proc.stdin.close()
        except (OSError, ValueError):  # it is gone already
            pass

    def close(self) -> None:
        """Stop the child and wait for it (killed if it does not end in time); twice is harmless."""
        if self._closed:
            return
        self._closed = True
        self.stop()
        try:
            self.proc.wait(EXIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        try:
            for line in self.proc.stdout:  # what it said last: its CPU time
                if line.startswith("cpu_s "):
                    self.cpu_s = float(line.split()[1])
        except (OSError, ValueError):
            pass
        self.proc.stdout.close()


def forkable() -> bool:
    """Whether the devices' process can be forked from this one: on Linux, with no thread but the main one."""
    return (os.environ.get(START_ENV, "fork") != "spawn" and hasattr(os, "fork") and sys.platform.startswith("linux")
            and threading.active_count() == 1 and threading.current_thread() is threading.main_thread())


class _Forked:
    """A forked child, with what :class:`DeviceProcess` uses of ``subprocess.Popen``'s interface."""

    def __init__(self, pid: int, stdin_fd: int, stdout_fd: int):
        self.pid = pid
        self.returncode: int | None = None
        self.stdin = open(stdin_fd, "w", buffering=1)  # noqa: SIM115  (the child's stdin, line by line)
        self.stdout = open(stdout_fd)  # noqa: SIM115

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # reaped elsewhere
                self.returncode = -1
                return self.returncode
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(f"bench sim-device (pid {self.pid})", timeout)
            time.sleep(0.002)
        return self.returncode

    def kill(self) -> None:
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGKILL)


def _fork(args: list[str], keep_fds: list[int]) -> _Forked:
    """``bench sim-device ARGS`` in a child forked from this process: its stdin and stdout pipes to ours."""
    in_r, in_w = os.pipe()
    out_r, out_w = os.pipe()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    try:
        pid = os.fork()
    except OSError:  # no process to be had (EAGAIN, ENOMEM): nothing of the pipes kept
        for fd in (in_r, in_w, out_r, out_w):
            os.close(fd)
        raise
    if pid == 0:  # the child: never returns
        try:
            os.setsid()
            os.dup2(in_r, 0)
            os.dup2(out_w, 1)
            _close_all_but({0, 1, 2, *keep_fds})
            _child(args)
        finally:
            os._exit(1)
    os.close(in_r)
    os.close(out_w)
    return _Forked(pid, in_w, out_r)


def _close_all_but(keep: set[int]) -> None:
    """What the bench had open is not the devices' (as ``close_fds`` for a spawned child)."""
    for name in os.listdir("/proc/self/fd"):
        fd = int(name)
        if fd not in keep:
            with contextlib.suppress(OSError):
                os.close(fd)


def _name(name: bytes) -> None:
    """This process's name as the kernel shows it (prctl PR_SET_NAME), so that ps -o comm and top tell it apart."""
    import ctypes

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(15, ctypes.c_char_p(name), 0, 0, 0)


def is_devices_process(pid: int) -> bool:
    """Whether ``pid`` is a devices' process of ``bench run``: spawned (``bench sim-device`` on its command line)
    or forked (its name)."""
    try:
        with open(f"/proc/{pid}/comm", "rb") as f:
            if f.read().strip() == PROCESS_NAME:
                return True
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return b"sim-device" in f.read()
    except OSError:
        return False


def _child(args: list[str]) -> None:
    """The forked child's life: the signals and standard streams of a new process, then the command; its exit
    code as that command's would be. Only ``os._exit`` ends it."""
    code = 1
    try:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        for sig in (signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, signal.SIG_DFL)
        with contextlib.suppress(ValueError):
            signal.set_wakeup_fd(-1)
        _name(PROCESS_NAME)
        # the bench's streams may be a test runner's buffers: the child's are its descriptors
        sys.stdin = open(0, closefd=False)  # noqa: SIM115
        sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
        from .cli import cli

        try:
            cli.main(args=args, prog_name="bench", standalone_mode=True)
            code = 0
        except SystemExit as end:
            code = end.code if isinstance(end.code, int) else (0 if end.code is None else 1)
    except BaseException:
        with contextlib.suppress(Exception):
            traceback.print_exc()
    finally:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(code)
