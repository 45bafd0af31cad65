"""Test helpers for the hardware path: ``bench sim-device`` in a process of its own behind pseudo-terminal
null modems, the bench.toml a host would hold for it, and ``bench`` run as a separate host process.

Two pseudo-terminals joined by a :class:`NullModem` stand for a cable between two adapters: the
device process opens one end, the host the other, and each sees a real serial port (python-can's
slcan driver or pyserial). ``slcan`` wiring puts both devices on one CAN bus through one pair of
slcan adapters; ``serial`` wiring gives each device a serial line of its own.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import subprocess
import sys
import termios
import threading
from dataclasses import dataclass, field
from pathlib import Path

from drivers.pty import PtyPort, open_pty

WIRINGS = ("slcan", "serial")
SIM_DEVICE_START_S = 120.0  # the first start loads (or compiles) the simulation's kernels
HOST_RUN_TIMEOUT_S = 180.0  # a host run that takes longer than this has hung

# The host under test, with the modules it imported written to a file at exit (only by the bench's
# own process: the recorder's forked log writer leaves through os._exit and writes nothing).
_HOST_WRAPPER = """\
import atexit, json, os, runpy, sys
pid, out = os.getpid(), os.environ["EMA_TEST_MODULES_OUT"]
def dump():
    if os.getpid() == pid:
        with open(out, "w") as f:
            json.dump(sorted(sys.modules), f)
atexit.register(dump)
sys.argv[0] = "bench"
runpy.run_module("bench", run_name="__main__", alter_sys=True)
"""


class NullModem:
    """Copies bytes both ways between the master ends of two pseudo-terminals, each way on its own thread.

    Full duplex, as a cable is: a host slow to read telemetry holds back the telemetry (back-pressure, as
    a device in ``--fast`` needs), never the heartbeat going the other way. With one thread for both ways a
    telemetry write blocked on a slow host holds the heartbeat back too, and a run here under load ended in
    the device's watchdog fault (0.25 s without a heartbeat). An end
    can be marked unheard (no program has it open): what travels towards it is dropped, as on a cable
    with nobody listening, instead of filling the kernel's buffer.
    """

    def __init__(self, a: PtyPort, b: PtyPort):
        self.a, self.b = a, b
        self.unheard: set[int] = set()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._carry, args=ends, name=f"null modem {i}", daemon=True)
                         for i, ends in enumerate(((a, b), (b, a)))]
        for thread in self._threads:
            thread.start()

    def _carry(self, src: PtyPort, dst: PtyPort) -> None:
        """One way: what src's program writes, dst's program reads."""
        while not self._stop.is_set():
            readable, _, _ = select.select([src._fd], [], [], 0.05)
            if not readable:
                continue
            try:
                view = memoryview(os.read(src._fd, 65536))
            except OSError:
                continue
            while view and dst._fd not in self.unheard and not self._stop.is_set():
                _, writable, _ = select.select([], [dst._fd], [], 0.05)
                if writable:
                    try:
                        view = view[os.write(dst._fd, view):]
                    except BlockingIOError:
                        pass

    @contextlib.contextmanager
    def heard(self, end: PtyPort):
        """While a program has ``end``'s slave open: stale bytes flushed first, nothing dropped."""
        termios.tcflush(end._slave_fd, termios.TCIFLUSH)
        self.unheard.discard(end._fd)
        try:
            yield
        finally:
            self.unheard.add(end._fd)

    def close(self):
        self._stop.set()
        for thread in self._threads:
            thread.join()
        self.a.close()
        self.b.close()


def stderr_line(proc: subprocess.Popen, timeout_s: float = SIM_DEVICE_START_S) -> str:
    readable, _, _ = select.select([proc.stderr], [], [], timeout_s)
    assert readable, "sim-device did not start in time"
    return proc.stderr.readline()


def subprocess_env(**extra: str) -> dict[str, str]:
    """This worktree's code in the child (PYTHONPATH inherited), no analytics, no stray bench config."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("EMA_BENCH_")}
    return {**env, "RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg", **extra}


@dataclass
class Cable:
    """One null modem: the device's end and the host's end."""

    device_end: PtyPort
    host_end: PtyPort
    modem: NullModem

    @classmethod
    def open(cls) -> "Cable":
        device_end, host_end = open_pty(), open_pty()
        cable = cls(device_end, host_end, NullModem(device_end, host_end))
        cable.modem.unheard.add(host_end._fd)
        return cable

    def close(self) -> None:
        self.modem.close()


@dataclass
class Bench:
    """What the host sees: a wiring, its cables, and (unless ``unanswered``) ``bench sim-device`` behind them."""

    wiring: str
    cables: list[Cable]
    proc: subprocess.Popen | None = None
    banner: str = ""
    _stopped: bool = field(default=False, repr=False)

    def toml(self, output_dir: str | os.PathLike, **sections: dict) -> str:
        """A bench.toml for this bench; ``sections`` add or replace keys, e.g. limits={"current_a": 5.0}."""
        tables: dict[str, dict] = {"backend": {"kind": "hardware"}}
        if self.wiring == "slcan":
            port = self.cables[0].host_end.slave_path
            for device in ("ema", "load_sim"):
                tables[device] = {"transport": "can", "interface": "slcan", "channel": port}
        else:
            for device, cable in zip(("ema", "load_sim"), self.cables):
                tables[device] = {"transport": "serial", "port": cable.host_end.slave_path}
        # one second without telemetry before an abort: the CI machine is shared, a real bench's host is not
        tables["run"] = {"output_dir": str(output_dir), "telemetry_timeout_s": 1.0}
        for name, values in sections.items():
            tables.setdefault(name, {}).update(values)
        lines = []
        for name, values in tables.items():
            lines.append(f"[{name}]")
            lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
        return "\n".join(lines) + "\n"

    def write_toml(self, path: Path, **sections: dict) -> Path:
        path.write_text(self.toml(path.parent / "runs", **sections))
        return path

    @contextlib.contextmanager
    def host_attached(self):
        """While a host program has the host ends open."""
        with contextlib.ExitStack() as stack:
            for cable in self.cables:
                stack.enter_context(cable.modem.heard(cable.host_end))
            yield

    def stop(self) -> str:
        """Stop the sim-device (SIGTERM) and return its stderr."""
        err = ""
        if self.proc is not None and not self._stopped:
            self._stopped = True
            self.proc.terminate()
            try:
                _, err = self.proc.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                _, err = self.proc.communicate(timeout=10)
        return err

    def close(self) -> None:
        self.stop()
        for cable in self.cables:
            cable.close()


def open_bench(wiring: str, *sim_device_args: str, unanswered: bool = False) -> Bench:
    """Cables for ``wiring`` and ``bench sim-device`` on their device ends (none if ``unanswered``)."""
    assert wiring in WIRINGS, wiring
    cables = [Cable.open() for _ in range(1 if wiring == "slcan" else 2)]
    bench = Bench(wiring, cables)
    if unanswered:
        for cable in cables:
            cable.modem.unheard.add(cable.device_end._fd)
        return bench
    if wiring == "slcan":
        where = ["--ema-interface", "slcan", "--ema-channel", cables[0].device_end.slave_path]
    else:
        where = ["--ema-serial", cables[0].device_end.slave_path, "--load-serial", cables[1].device_end.slave_path]
    try:
        bench.proc = subprocess.Popen([sys.executable, "-m", "bench", "sim-device", *where, *sim_device_args],
                                      stderr=subprocess.PIPE, text=True, env=subprocess_env())
        bench.banner = stderr_line(bench.proc)
        assert bench.banner.startswith("sim-device: EMA on"), bench.banner + bench.stop()
    except BaseException:
        bench.close()
        raise
    return bench


@dataclass
class HostRun:
    returncode: int
    stdout: str
    stderr: str
    modules: list[str]  # every module the host process had imported when it exited

    @property
    def json(self) -> dict:
        return json.loads(self.stdout)


def run_host(bench: Bench, *args: str, workdir: Path, timeout_s: float = HOST_RUN_TIMEOUT_S) -> HostRun:
    """``python -m bench ARGS`` as the host process, with the bench's cables heard while it runs."""
    modules_file = workdir / f"modules-{os.getpid()}-{threading.get_ident()}.json"
    env = subprocess_env(EMA_TEST_MODULES_OUT=str(modules_file))
    with bench.host_attached():
        proc = subprocess.run([sys.executable, "-c", _HOST_WRAPPER, *args], capture_output=True, text=True,
                              env=env, timeout=timeout_s, cwd=workdir)
    modules = json.loads(modules_file.read_text()) if modules_file.exists() else []
    modules_file.unlink(missing_ok=True)
    return HostRun(proc.returncode, proc.stdout, proc.stderr, modules)


def device_states(bench: Bench, config_path: Path) -> dict[str, object]:
    """Connect to the bench's devices as a host would and return each one's status."""
    from bench.config import load_config
    from bench.devices import open_devices

    with bench.host_attached():
        devices = open_devices(load_config(config_path, env={}), timeout_s=2.0)
        try:
            devices.ema.connect()
            devices.load.connect()
            return {"ema": devices.ema.status, "load_sim": devices.load.status}
        finally:
            devices.close()
