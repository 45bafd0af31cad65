"""The virtual devices in a process of their own, reached through a real python-can interface driver (slcan).

Two pseudo-terminals joined by a null modem stand for two slcan adapters on one CAN bus: the
``bench sim-device`` process opens one, this test the other. What one adapter transmits the other
receives, in slcan's own ASCII framing, through python-can's slcan driver on both sides.
"""

import os
import subprocess
import sys

from bench.upload import upload
from drivers.catalogue import State
from drivers.device import start_all
from drivers.ema import EmaClient
from drivers.link import Link
from drivers.loadsim import LoadSimClient
from drivers.pty import open_pty
from drivers.resources import TransportSpec, open_transport
from profiles.model import load as load_profile
from sim_backend.params import SimParams

from hw_helpers import NullModem, stderr_line


def test_virtual_devices_in_another_process_over_slcan():
    device_end, host_end = open_pty(), open_pty()
    modem = NullModem(device_end, host_end)
    env = dict(os.environ, RERUN_ANALYTICS="0")
    proc = subprocess.Popen(
        [sys.executable, "-m", "bench", "sim-device", "--ema-interface", "slcan", "--ema-channel",
         device_end.slave_path, "--fast"],
        stderr=subprocess.PIPE, text=True, env=env,
    )
    try:
        line = stderr_line(proc)
        assert line.startswith("sim-device: EMA on CAN slcan:"), line
        link = Link(open_transport(TransportSpec(interface="slcan", channel=host_end.slave_path)))
        ema, load = EmaClient(link, timeout_s=2.0), LoadSimClient(link, timeout_s=2.0)
        try:
            ema.connect()
            load.connect()
            upload(ema, load, load_profile("step").with_duration(0.3), SimParams())
            samples = []
            ema.add_sample_listener(samples.append)
            ema.arm(77)
            load.arm(77)
            start_all([ema, load], 77)
            status = ema.wait_for_state({State.SAFE}, timeout_s=60)
        finally:
            ema.close()
            load.close()
            link.close()
        assert status.stop_cause.name == "COMPLETE"
        assert [s.sample_counter for s in samples] == list(range(300))
        assert ema.dropped_samples == 0
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=10)
        modem.close()
    assert proc.returncode == 0, err
    assert "sim-device: stopped" in err


def test_sim_device_with_a_missing_port_is_one_line_and_exit_2():
    proc = subprocess.run(
        [sys.executable, "-m", "bench", "sim-device", "--ema-serial", "/dev/no-such-port", "--load-serial", "/dev/no-such-2"],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: cannot open serial port '/dev/no-such-port'"), proc.stderr
