"""The devices' heartbeat watchdog while running, as docs/protocol.md states it: no heartbeat for
watchdog_timeout_s -> stopping at that sample of device time, i_q*'s limit ramped to zero over 20 ms
with telemetry on, then fault watchdog latched and nothing more sent."""

import time

import numpy as np
import pytest

from bench.upload import upload
from drivers.catalogue import Fault, State
from drivers.device import start_all
from profiles.model import load as load_profile
from sim_backend.params import SimParams
from sim_backend.virtual_ema import WATCHDOG_RAMP_S
from wire_helpers import TRANSPORTS, make_wire


@pytest.mark.parametrize("kind", TRANSPORTS)
def test_a_quiet_host_trips_the_watchdog_to_the_millisecond_of_device_time(kind):
    w = make_wire(kind, realtime=True)
    try:
        w.ema.connect()
        w.load.connect()
        upload(w.ema, w.load, load_profile("sinusoid").with_duration(10.0), SimParams())
        samples = []
        w.ema.add_sample_listener(samples.append)
        w.ema.arm(5)
        w.load.arm(5)
        start_all([w.ema, w.load], 5)
        w.ema.wait_for_status(lambda s: s.state == State.RUNNING)
        while len(samples) < 300:
            time.sleep(0.01)
        for client in (w.ema, w.load):  # the host goes quiet (on a shared bus both beat on one link)
            client.stop_heartbeat()
        status = w.ema.wait_for_state({State.FAULT}, timeout_s=3.0)
        assert status.fault == Fault.WATCHDOG
        ema = w.bench.ema
        trip_sample, heartbeat_device_s = ema.watchdog_trip
        timeout_s, hz = ema.watchdog_timeout_s, ema.params["telemetry_hz"]
        # the first sample due after the timeout, on the device's clock: within one sample period
        assert 0.0 < trip_sample / hz - (heartbeat_device_s + timeout_s) <= 1.0 / hz
        ramp = round(WATCHDOG_RAMP_S * hz)
        assert ema.samples_sent == trip_sample + ramp  # then nothing more: the power stage is off
        w.load.wait_for_state({State.FAULT, State.SAFE})
        time.sleep(0.1)
        got = {s.sample_counter: s for s in samples}
        assert max(got) == trip_sample + ramp - 1  # no motion frame after the ramp
        # i_q* as applied (one sample behind the limit: the DSP's computation delay) within the ramp's limit
        limits = SimParams().i_max_a * (ramp - 1 - np.arange(ramp)) / ramp
        for j in range(1, ramp):
            if trip_sample + j in got:
                assert abs(got[trip_sample + j].i_q_ref_a) <= limits[j - 1] + 1e-3, j
    finally:
        w.close()
