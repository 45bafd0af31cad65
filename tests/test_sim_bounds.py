"""A simulation's cost is bounded before it starts, and its compiled calls are short enough for a signal."""

import signal
import threading

import numpy as np
import pytest

from bench.simrun import MAX_LOG_BYTES, MAX_RK4_STEPS, cost_of, run_profile, scenario_for
from profiles import model
from sim_backend import engine
from sim_backend.errors import ParameterError
from sim_backend.params import SimParams


def _calls(monkeypatch):
    """Record the plant steps of every compiled call."""
    steps = []
    original = engine.Simulation._call

    def counting(self, k0, n_periods, log):
        steps.append(n_periods * int(self.params.substeps))
        return original(self, k0, n_periods, log)

    monkeypatch.setattr(engine.Simulation, "_call", counting)
    return steps


def test_long_advances_are_split_into_bounded_calls_with_the_same_numbers(monkeypatch):
    step = model.load("step")
    whole = engine.Simulation(SimParams(), "pid", scenario_for(step), log_every=7).advance(3000)
    monkeypatch.setattr(engine, "CHUNK_RK4_STEPS", 1000)  # 200 periods a call at 5 substeps
    steps = _calls(monkeypatch)
    sim = engine.Simulation(SimParams(), "pid", scenario_for(step), log_every=7)
    steps.clear()
    parts = sim.advance(3000)
    assert len(steps) == 15 and max(steps) <= 1000
    np.testing.assert_array_equal(whole, parts)


def test_the_largest_parameters_still_make_short_calls(monkeypatch):
    params = SimParams().with_overrides({"substeps": "100", "current_loop_hz": "100000", "position_loop_hz": "10000"})
    steps = _calls(monkeypatch)
    run_profile(model.load("step").with_duration(0.1), params)
    assert max(steps) <= engine.CHUNK_RK4_STEPS and sum(steps) == 0.1 * 100_000 * 100


def test_ctrl_c_lands_between_calls(monkeypatch):
    steps = _calls(monkeypatch)
    sim = engine.Simulation(SimParams(), "pid", scenario_for(model.load("step")))
    steps.clear()
    periods = 600 * 10_000  # 600 s: 3e7 plant steps, 300 calls, seconds of work
    timer = threading.Timer(0.3, signal.raise_signal, (signal.SIGINT,))
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            sim.advance(periods)
    finally:
        timer.cancel()
        timer.join()
    assert 0 < len(steps) < periods * 5 // engine.CHUNK_RK4_STEPS  # interrupted part-way, not at the end


@pytest.mark.parametrize("duration, rate, words", [
    (7000.0, 1000.0, "GB of logged samples"),
    (600.0, 10000.0, "GB of logged samples"),
])
def test_a_simulation_beyond_the_memory_bound_is_refused_before_it_starts(duration, rate, words):
    profile = model.load("step").with_duration(duration)
    assert cost_of(profile, SimParams(), rate).log_bytes > MAX_LOG_BYTES
    with pytest.raises(ParameterError, match=words):
        run_profile(profile, SimParams(), sample_rate_hz=rate)


def test_a_simulation_beyond_the_compute_bound_is_refused_before_it_starts():
    params = SimParams().with_overrides({"substeps": "100", "current_loop_hz": "100000", "position_loop_hz": "10000"})
    profile = model.load("step").with_duration(2000.0)
    assert cost_of(profile, params, 100.0).rk4_steps > MAX_RK4_STEPS
    with pytest.raises(ParameterError, match="plant steps"):
        run_profile(profile, params, sample_rate_hz=100.0)


def test_a_long_simulation_is_announced():
    heard = []
    run_profile(model.load("step").with_duration(0.1), SimParams(), announce=heard.append)
    assert heard == []
    params = SimParams().with_overrides({"substeps": "100", "current_loop_hz": "100000", "position_loop_hz": "10000"})
    profile = model.load("step").with_duration(10.0)
    with pytest.raises(KeyboardInterrupt):  # announced first, then stopped: the announcement is what is tested
        run_profile(profile, params, announce=lambda text: (heard.append(text), signal.raise_signal(signal.SIGINT)))
    assert len(heard) == 1 and "1e+08 plant steps" in heard[0]


@pytest.mark.parametrize("load, j_flap", [({"kind": "damper", "damping_nms_per_rad": 1e4}, "0.01"),
                                          ({"kind": "spring", "stiffness_nm_per_rad": -1e6}, "1e-4")])
def test_a_load_too_stiff_for_the_plant_step_is_refused(load, j_flap):
    from bench.simrun import check_load_step

    profile = model.from_dict({"name": "stiff", "duration_s": 0.1, "load": load,
                               "reference": {"kind": "step", "amplitude_rad": 0.1}})
    with pytest.raises(ParameterError, match="load is too stiff for the plant step"):
        run_profile(profile, SimParams().with_overrides({"j_flap_kgm2": j_flap}))
    check_load_step(profile, SimParams().with_overrides({"j_flap_kgm2": j_flap, "substeps": "100",
                                                         "current_loop_hz": "100000", "position_loop_hz": "10000"}))
