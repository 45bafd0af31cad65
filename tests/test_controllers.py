"""The closed loops: PID reaches its target, CNFTSMC runs the paper's profiles inside the bench's limits,
chunking is exact, and halving the integration step converges (the CNFTSMC's own tests: test_cnftsmc.py)."""

import numpy as np
import pytest

from bench.simrun import run_profile, scenario_for
from profiles import model
from profiles.envelope import BenchLimits
from sim_backend.engine import Simulation
from sim_backend.params import SimParams


@pytest.fixture(scope="module")
def step():
    return model.load("step")


def test_pid_step_reaches_its_target(step):
    out = run_profile(step, SimParams(), "pid")
    m = out.metrics
    assert abs(m.steady_state_error_rad) < 2e-3
    assert m.settling_time_s < 0.5
    assert m.overshoot_pct < 5.0
    assert out.result["theta_s_rad"][-1] == pytest.approx(1.0, abs=3e-3)


def test_pid_position_integrator_drives_a_backlash_limit_cycle(step):
    """The textbook backlash effect: an integrator around load-side feedback hunts across the gap."""
    base = run_profile(step.with_duration(4.0), SimParams(), "pid").metrics
    with_i = run_profile(step.with_duration(4.0), SimParams(pid_pos_ki_per_s2=400.0), "pid").metrics
    assert with_i.gap_crossings_per_s > base.gap_crossings_per_s


@pytest.mark.parametrize("name", ["step", "sinusoid"])
def test_cnftsmc_runs_the_paper_profiles_without_diverging(name):
    prof = model.load(name)
    out = run_profile(prof, SimParams(), "cnftsmc")
    r = out.result
    for channel in ("theta_s_rad", "theta_rad", "i_q_a", "u_q_v", "ctrl_a", "ctrl_b"):
        assert np.all(np.isfinite(r[channel])), channel
    # inside the bench's soft travel limit, and the measured current (not the clamped command) within
    # 5 % of the drive's limit: the current loop may overshoot its reference, the clamp cannot
    assert np.max(np.abs(r["theta_s_true_rad"])) < BenchLimits().travel_rad
    assert np.max(np.abs(r["i_q_a"])) <= 1.05 * SimParams().i_max_a


@pytest.mark.parametrize("controller", ["pid", "cnftsmc"])
def test_advancing_in_chunks_equals_one_run(step, controller):
    params = SimParams(current_noise_a=0.02)
    whole = Simulation(params, controller, scenario_for(step)).advance(3000)
    sim = Simulation(params, controller, scenario_for(step))
    parts = np.concatenate([sim.advance(n) for n in (1, 999, 7, 1993)], axis=1)
    np.testing.assert_array_equal(whole, parts)


def test_log_decimation_keeps_the_device_timeline(step):
    sim = Simulation(SimParams(), "pid", scenario_for(step), log_every=10)
    log = np.concatenate([sim.advance(n) for n in (15, 25, 60)], axis=1)
    np.testing.assert_allclose(log[0], np.arange(10) * 1e-3, atol=1e-15)


def test_halving_the_integration_step_converges_in_closed_loop(step):
    """PID loop, RK4 at 20 µs (the default) against 10 µs and 5 µs: differences shrink and are small.

    (The CNFTSMC loop is left out: its sgn switching makes trajectories sensitive to any perturbation,
    so it tests the controller, not the integrator; docs/PAPER.md.)
    """
    prof = step.with_duration(0.5)
    runs = [run_profile(prof, SimParams(substeps=n), "pid").result["theta_s_true_rad"] for n in (5, 10, 20)]
    d1 = np.max(np.abs(runs[0] - runs[2]))
    d2 = np.max(np.abs(runs[1] - runs[2]))
    assert d1 < 1e-4  # rad of flap, under 1 % of the backlash at the flap (1.33 mrad)
    assert d2 <= d1
