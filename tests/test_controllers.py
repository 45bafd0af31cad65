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


def test_every_logged_channel_is_written_once_from_its_own_source():
    """Each source gets a distinct value; each must come back under its own name, and no row slot is left
    unwritten. The row's indices are looked up by name, so this holds whatever order LOG_CHANNELS takes."""
    from sim_backend import cnftsmc, dsp, engine, pid, plant

    d = np.arange(dsp.N_DSP) + 100.0
    x = np.arange(plant.N_STATE) + 200.0
    ref = np.array([301.0, 302.0, 303.0, 304.0])
    row = np.full(engine.N_LOG, np.nan)
    engine._log_row(row, 1.0, ref, d, x, 401.0, 402.0, 403.0, 404.0)
    expected = {
        "t_s": 1.0, "theta_s_ref_rad": ref[0], "theta_s_ref_rate_rad_s": ref[1],
        "theta_s_rad": d[dsp.THETA_S], "omega_s_rad_s": d[dsp.OMEGA_S_HAT], "theta_rad": d[dsp.THETA_M],
        "omega_rad_s": d[dsp.OMEGA_HAT], "i_q_a": d[dsp.I_Q], "i_q_ref_a": d[dsp.IQ_REF_ACTIVE], "i_d_a": d[dsp.I_D],
        "u_q_v": d[dsp.U_Q_APPLIED], "u_d_v": d[dsp.U_D_APPLIED], "gear_torque_nm": 401.0, "load_torque_nm": 402.0,
        "ctrl_a": 403.0, "ctrl_b": 404.0, "voltage_saturated": d[dsp.VOLT_SAT], "current_saturated": d[dsp.CUR_SAT],
        "theta_s_true_rad": x[plant.THETA_S], "theta_true_rad": x[plant.THETA], "omega_s_true_rad_s": x[plant.OMEGA_S],
    }
    assert set(expected) == set(engine.LOG_CHANNELS)
    assert {name: row[engine.COL[name]] for name in engine.LOG_CHANNELS} == expected
    # and each controller's two internals land in ctrl_a, ctrl_b
    c = np.arange(cnftsmc.N_STATE) + 500.0
    assert engine._controller_channels(engine.CTRL_CNFTSMC, c) == (c[cnftsmc.S1], c[cnftsmc.S2])
    c = np.arange(pid.N_STATE) + 600.0
    assert engine._controller_channels(engine.CTRL_PID, c) == (c[pid.OMEGA_REF], c[pid.SPEED_INT])


@pytest.mark.parametrize("controller", ["pid", "cnftsmc"])
def test_the_period_stepper_follows_the_fixed_step_in_closed_loop(step, controller):
    """The long step between contact changes (the default) against every period in 20 µs steps: the
    closed loops' trajectories agree far below an encoder count (48 µrad of flap) over the step's rise."""
    prof = step.with_duration(0.5)
    runs = [Simulation(SimParams(), controller, scenario_for(prof), log_every=10, fixed_step=fixed).run(0.5)
            for fixed in (False, True)]
    assert np.max(np.abs(runs[0]["theta_s_true_rad"] - runs[1]["theta_s_true_rad"])) < 1e-6
