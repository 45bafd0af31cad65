"""Checks on a run's log shared by the in-process tests (test_run.py) and the cross-process ones
(test_hardware_path.py): the run against ``bench sim``, and what the host sent before a refusal."""

from __future__ import annotations

import numpy as np
import pytest

from bench.simrun import run_profile
from drivers.link import default_codec
from profiles.model import Profile
from sim_backend.params import SimParams

# half a wire step of the signals each kind of metric is made of (the flap angle 1 µrad, currents 1 mA,
# voltages 25 mV, and the hypot of two voltages up to √2 of half a step), with margin; else 1e-3
_ABS_TOLERANCE = {"_rad": 2e-6, "_a": 1e-3, "_v": 0.025}
MOTION_MESSAGES = ("START", "EMA_PROFILE_SET", "LOAD_PROFILE_SET", "EMA_PARAM_WRITE")
ARM = 2  # EMA_COMMAND's command code for ARM


def assert_run_equals_sim(out: dict, log, profile: Profile, controller: str) -> None:
    """The run's flap angle is bench sim's sample for sample, and its metrics are bench sim's to the wire's
    quantisation."""
    sim_out = run_profile(profile, SimParams(), controller)
    sim = sim_out.metrics.as_dict()
    got, want = log.telemetry()["theta_s_rad"], sim_out.result["theta_s_rad"]
    assert got.size == want.size, (got.size, want.size, out["dropped_samples"])
    diverged = np.flatnonzero(np.abs(got - want) > 1e-6)
    assert diverged.size == 0, (f"the run's flap angle leaves bench sim's at sample {diverged[:5]}:"
                                f" {got[diverged[:5]]} vs {want[diverged[:5]]}")
    for name, value in out["metrics"].items():
        if value is None:
            assert sim[name] is None, name
            continue
        tolerance = next((t for suffix, t in _ABS_TOLERANCE.items() if name.endswith(suffix)), 1e-3)
        assert value == pytest.approx(sim[name], rel=1e-3, abs=tolerance), (name, value, sim[name])


def motion_sent(log) -> list[tuple[int, bytes]]:
    """Every frame the host sent that configures, arms or starts motion: (frame id, data)."""
    codec = default_codec()
    motion = {codec[n].frame_id for n in MOTION_MESSAGES}
    arm = codec["EMA_COMMAND"].frame_id
    return [(fid, data) for _, is_rx, fid, data, _ in log.frames()
            if not is_rx and (fid in motion or (fid == arm and data[0] == ARM))]


def sent_anything(log) -> bool:
    return any(not is_rx for _, is_rx, _, _, _ in log.frames())
