"""The virtual EMA's telemetry, received over the wire, equals ``bench sim`` within the telemetry's quantisation."""

import numpy as np
import pytest

from bench.simrun import run_profile
from bench.upload import upload
from drivers.catalogue import State
from drivers.device import start_all
from drivers.ema import FRAME_D, controller_terms
from drivers.link import default_codec
from profiles.model import load as load_profile
from sim_backend.params import SimParams

from wire_helpers import make_wire

# telemetry field -> (bench sim channel, message, signal): the scale of the signal is the tolerance
FIELDS = {
    "theta_s_rad": ("theta_s_rad", "EMA_TLM_A", "theta_s_rad"),
    "theta_s_ref_rad": ("theta_s_ref_rad", "EMA_TLM_A", "theta_s_ref_rad"),
    "theta_rad": ("theta_rad", "EMA_TLM_B", "theta_rad"),
    "omega_rad_s": ("omega_rad_s", "EMA_TLM_B", "omega_rad_s"),
    "omega_s_rad_s": ("omega_s_rad_s", "EMA_TLM_B", "omega_s_rad_s"),
    "i_q_a": ("i_q_a", "EMA_TLM_C", "i_q_a"),
    "i_q_ref_a": ("i_q_ref_a", "EMA_TLM_C", "i_q_ref_a"),
    "i_d_a": ("i_d_a", "EMA_TLM_C", "i_d_a"),
    "u_q_v": ("u_q_v", "EMA_TLM_D_PID", "u_q_v"),
    "u_d_v": ("u_d_v", "EMA_TLM_D_PID", "u_d_v"),
    "voltage_saturated": ("voltage_saturated", "EMA_TLM_C", "voltage_saturated"),
    "current_saturated": ("current_saturated", "EMA_TLM_C", "current_saturated"),
}


def _scale(message, signal):
    codec = default_codec()[message]
    return next(s.scale for s in codec.signals if s.name == signal)


@pytest.mark.parametrize("kind,controller,profile", [
    ("can", "pid", "step"), ("can", "cnftsmc", "step"), ("serial", "pid", "sinusoid"), ("can", "binv", "step"),
    ("serial", "binv", "sinusoid"),
])
def test_wire_telemetry_equals_bench_sim(kind, controller, profile):
    prof = load_profile(profile).with_duration(1.0)
    params = SimParams()
    expected = run_profile(prof, params, controller, 10000.0).result.data
    w = make_wire(kind)
    try:
        w.ema.connect()
        w.load.connect()
        upload(w.ema, w.load, prof, params, controller)
        samples = []
        w.ema.add_sample_listener(samples.append)
        w.ema.arm(1)
        w.load.arm(1)
        start_all([w.ema, w.load], 1)
        w.ema.wait_for_state({State.SAFE}, timeout_s=30)
        w.load.wait_for_state({State.SAFE}, timeout_s=30)
    finally:
        w.close()
    assert len(samples) == 1000 and w.ema.dropped_samples == 0
    got = {f: np.array([getattr(s, f) for s in samples]) for f in samples[0]._fields}
    ctrl_msg, (ctrl_a, ctrl_b) = FRAME_D[controller], controller_terms(controller)
    checks = dict(FIELDS)
    checks["ctrl_a"] = ("ctrl_a", ctrl_msg, ctrl_a)
    checks["ctrl_b"] = ("ctrl_b", ctrl_msg, ctrl_b)
    for field, (channel, message, signal) in checks.items():
        want = expected[channel][::10]  # bench sim logs every 10 kHz period, the wire every tenth
        tolerance = _scale(message, signal) / 2 + 1e-9
        error = np.max(np.abs(got[field] - want))
        assert error <= tolerance, f"{field}: max error {error:g} > {tolerance:g}"
    # the run must be one that tests something: the flap moved and the reference was followed
    assert np.ptp(got["theta_s_rad"]) > 0.5
