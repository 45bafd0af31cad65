"""The envelope check's cost is bounded: a long profile is judged on windows, and the windows agree with the whole run."""

import dataclasses

import pytest

from bench.runner import actuator_of
from profiles import envelope, model
from sim_backend.params import SimParams

ACTUATOR = actuator_of(SimParams())

SHORT = {
    "sinusoid": {"kind": "sinusoid", "amplitude_rad": 0.2, "frequency_hz": 3.0, "phase_rad": 0.3},
    "triangle": {"kind": "triangle", "amplitude_rad": 0.2, "frequency_hz": 0.5},
    "chirp": {"kind": "chirp", "amplitude_rad": 0.03, "f0_hz": 0.5, "f1_hz": 15.0, "sweep_s": 10.0},
    "chirp_down": {"kind": "chirp", "amplitude_rad": 0.03, "f0_hz": 15.0, "f1_hz": 0.5, "sweep_s": 10.0},
    "step": {"kind": "step", "amplitude_rad": 0.5, "start_s": 1.0},
    "multistep": {"kind": "multistep", "amplitude_rad": 0.3, "dwell_s": 0.5},
}
LOADS = {
    "none": {"kind": "none"},
    "spring": {"kind": "spring", "stiffness_nm_per_rad": 50.0},
    "damper": {"kind": "damper", "damping_nms_per_rad": 20.0},
    "constant": {"kind": "constant", "torque_nm": 20.0},
    "sinusoid": {"kind": "sinusoid", "amplitude_nm": 10.0, "frequency_hz": 0.7},
}


def _profile(reference, load, duration_s=12.0):
    return model.from_dict({"name": "p", "duration_s": duration_s, "reference": reference, "load": load})


@pytest.mark.parametrize("load", LOADS)
@pytest.mark.parametrize("ref", SHORT)
def test_windows_agree_with_the_whole_run(monkeypatch, ref, load):
    profile = _profile(SHORT[ref], LOADS[load])
    whole = envelope.predict(profile, ACTUATOR)
    assert not envelope.grid(profile)[1]
    monkeypatch.setattr(envelope, "MAX_GRID_POINTS", 0)  # the same profile, judged on windows
    assert envelope.grid(profile)[1]
    windows = envelope.predict(profile, ACTUATOR)
    for name, full in dataclasses.asdict(whole).items():
        got = getattr(windows, name)
        # never below the whole run's peak by more than the grid's own resolution; above only for a
        # sinusoidal load, whose extremes the windows take together with the reference's (conservative)
        assert got >= full * (1 - 2e-3) - 1e-9, name
        if load != "sinusoid":
            assert got <= full * (1 + 2e-3) + 1e-9, name


def test_a_day_long_1000_hz_sinusoid_is_checked_on_a_bounded_grid():
    profile = _profile({"kind": "sinusoid", "amplitude_rad": 1e-3, "frequency_hz": 1000.0},
                       {"kind": "sinusoid", "amplitude_nm": 5.0, "frequency_hz": 0.01}, duration_s=86_400.0)
    t, windowed = envelope.grid(profile)
    assert windowed and t.size <= 3 * envelope.WINDOW_POINTS
    _, violations = envelope.check(profile, ACTUATOR, envelope.BenchLimits())
    assert {v.limit for v in violations} == {"voltage", "current"}


@pytest.mark.parametrize("ref", SHORT)
def test_every_reference_kind_has_bounded_windows_at_its_extremes(ref):
    reference = dict(SHORT[ref])
    for key in ("frequency_hz", "f0_hz", "f1_hz"):
        if key in reference:
            reference[key] = 1e-3 if key == "f0_hz" else 1000.0
    profile = _profile(reference, LOADS["none"], duration_s=86_400.0)
    t, windowed = envelope.grid(profile)
    assert windowed and t.size <= 16 * envelope.WINDOW_POINTS
