"""Physics of the plant: no torque through the gap, energy balance, an analytic linear check, convergence."""

import math

import numpy as np
import pytest

from sim_backend import plant
from sim_backend.params import SimParams
from sim_backend.plant import I_D, I_Q, OMEGA, OMEGA_S, THETA, THETA_S


def integrate(p, x, seconds, dt, u=(0.0, 0.0), inverter_on=True, load=0.0, every=1):
    kp = p.kernel_tuple()
    out = [x.copy()]
    for i in range(int(round(seconds / dt))):
        plant.rk4_step(kp, x, u[0], u[1], load, inverter_on, dt)
        if (i + 1) % every == 0:
            out.append(x.copy())
    return np.array(out)


def energy(p, xs):
    """Kinetic + gear-spring + magnetic energy (amplitude-invariant dq: magnetic 0.75·L·|i|²)."""
    delta = xs[:, THETA] - p.gear_ratio * xs[:, THETA_S]
    stretch = np.maximum(np.abs(delta) - p.alpha_rad, 0.0)
    return (
        0.5 * p.j_motor_kgm2 * xs[:, OMEGA] ** 2
        + 0.5 * p.j_flap_kgm2 * xs[:, OMEGA_S] ** 2
        + 0.5 * p.k_t_nm_per_rad * stretch**2
        + 0.75 * p.l_h * (xs[:, I_D] ** 2 + xs[:, I_Q] ** 2)
    )


def test_no_torque_is_passed_while_the_gear_is_in_the_gap():
    p = SimParams(b_flap_nms_per_rad=0.0)
    x = plant.new_state()
    x[OMEGA] = 1.0  # motor turning inside the gap, flap at rest: 0.02 rad of travel take 20 ms
    xs = integrate(p, x, 0.015, 1e-5, inverter_on=False)
    assert np.all(xs[:, OMEGA_S] == 0.0)
    assert np.all(xs[:, THETA_S] == 0.0)
    assert math.isclose(xs[-1, OMEGA], math.exp(-p.b_motor_nms_per_rad / p.j_motor_kgm2 * 0.015), rel_tol=1e-9)


def test_energy_is_conserved_without_friction_and_inverter_off():
    p = SimParams(b_motor_nms_per_rad=0.0, b_flap_nms_per_rad=0.0)
    x = plant.new_state()
    x[OMEGA] = 50.0  # the motor slams through the gap into the flap, repeatedly
    xs = integrate(p, x, 0.5, 5e-6, inverter_on=False)
    e = energy(p, xs)
    assert np.max(np.abs(e - e[0])) / e[0] < 1e-4


def test_energy_balance_with_friction_and_shorted_windings():
    """dE/dt = -B·w² - B_s·w_s² - 1.5·R·|i|² with u = 0 (inverter on, zero voltage)."""
    p = SimParams()
    x = plant.new_state()
    x[OMEGA] = 100.0
    dt = 2e-6
    xs = integrate(p, x, 0.2, dt)
    e = energy(p, xs)
    loss = (
        p.b_motor_nms_per_rad * xs[:, OMEGA] ** 2
        + p.b_flap_nms_per_rad * xs[:, OMEGA_S] ** 2
        + 1.5 * p.r_ohm * (xs[:, I_D] ** 2 + xs[:, I_Q] ** 2)
    )
    dissipated = np.concatenate([[0.0], np.cumsum(0.5 * (loss[1:] + loss[:-1]) * dt)])
    assert e[-1] < 0.5 * e[0]  # the run really dissipates
    assert np.max(np.abs(e + dissipated - e[0])) / e[0] < 1e-3


def test_linear_regime_matches_the_two_mass_natural_frequency():
    p = SimParams(alpha_rad=0.0, b_motor_nms_per_rad=0.0, b_flap_nms_per_rad=0.0)
    x = plant.new_state()
    x[THETA] = 0.01  # a twisted gear, released
    dt = 2e-6
    xs = integrate(p, x, 0.1, dt, inverter_on=False)
    delta = xs[:, THETA] - p.gear_ratio * xs[:, THETA_S]
    crossings = np.nonzero(np.diff(np.sign(delta)) != 0)[0]
    measured_period = 2.0 * np.mean(np.diff(crossings)) * dt
    wn = math.sqrt(p.k_t_nm_per_rad * (1.0 / p.j_motor_kgm2 + p.gear_ratio**2 / p.j_flap_kgm2))
    assert measured_period == pytest.approx(2.0 * math.pi / wn, rel=1e-3)


def test_locked_rotor_current_follows_the_rl_step():
    p = SimParams(j_motor_kgm2=1e9)  # locked rotor: no back-EMF
    dt = 1e-6
    xs = integrate(p, plant.new_state(), 0.01, dt, u=(0.0, 10.0), every=1000)
    t = np.arange(len(xs)) * dt * 1000
    expected = 10.0 / p.r_ohm * (1.0 - np.exp(-p.r_ohm / p.l_h * t))
    assert np.max(np.abs(xs[:, I_Q] - expected)) < 1e-6


def test_voltage_limit_is_a_circle():
    ud, uq = plant.limit_voltage(300.0, 400.0, 100.0)
    assert math.hypot(ud, uq) == pytest.approx(100.0)
    assert ud / uq == pytest.approx(0.75)
    assert plant.limit_voltage(3.0, 4.0, 100.0) == (3.0, 4.0)


def test_halving_the_step_converges_through_gear_impacts():
    """Open loop, the motor driven at constant voltage into the flap: the step at 20 µs is converged."""
    p = SimParams()
    finals = []
    for dt in (20e-6, 10e-6, 5e-6, 2.5e-6):
        xs = integrate(p, plant.new_state(), 0.2, dt, u=(0.0, 60.0), every=int(round(1e-3 / dt)))
        finals.append(xs)
    errs = [np.max(np.abs(f[:, THETA_S] - finals[-1][:, THETA_S])) for f in finals[:-1]]
    assert errs[0] < 1e-6  # rad of flap at 20 µs
    assert errs[1] < errs[0] and errs[2] < errs[1]


# --- the period stepper the engine uses (issue 14): long RK4 steps between contact changes, short ones
# --- split at the contact instant where the gear changes branch; the same physics must hold for it


def advance(p, x, seconds, u=(0.0, 0.0), load=0.0, every=1, period_s=1e-4):
    """Integrate with plant.advance_period as the engine does, at p.substeps; the state after every ``every`` periods."""
    kp = p.kernel_tuple()
    q = plant.reciprocals(kp)
    n_smooth, n_impact = plant.steps_per_period(p)
    out = [x.copy()]
    for i in range(int(round(seconds / period_s))):
        plant.advance_period(kp, q, x, u[0], u[1], load, period_s, n_smooth, n_impact)
        if (i + 1) % every == 0:
            out.append(x.copy())
    return np.array(out)


def test_period_stepper_balances_energy_with_friction_and_shorted_windings():
    p = SimParams()
    x = plant.new_state()
    x[OMEGA] = 100.0
    period = 1e-4
    xs = advance(p, x, 0.2, period_s=period)
    e = energy(p, xs)
    loss = (
        p.b_motor_nms_per_rad * xs[:, OMEGA] ** 2
        + p.b_flap_nms_per_rad * xs[:, OMEGA_S] ** 2
        + 1.5 * p.r_ohm * (xs[:, I_D] ** 2 + xs[:, I_Q] ** 2)
    )
    dissipated = np.concatenate([[0.0], np.cumsum(0.5 * (loss[1:] + loss[:-1]) * period)])
    assert e[-1] < 0.5 * e[0]
    assert np.max(np.abs(e + dissipated - e[0])) / e[0] < 1e-3


def test_period_stepper_keeps_the_two_mass_natural_frequency():
    """As the linear-regime check above, with the windings' coupling made negligible (the stepper's inverter is on)."""
    p = SimParams(alpha_rad=0.0, b_motor_nms_per_rad=0.0, b_flap_nms_per_rad=0.0, flux_wb=1e-4)
    x = plant.new_state()
    x[THETA] = 0.01
    period = 1e-4
    xs = advance(p, x, 0.1, period_s=period)
    delta = xs[:, THETA] - p.gear_ratio * xs[:, THETA_S]
    crossings = np.nonzero(np.diff(np.sign(delta)) != 0)[0]
    # a crossing's instant, interpolated between the periods that hold it
    frac = delta[crossings] / (delta[crossings] - delta[crossings + 1])
    times = (crossings + frac) * period
    measured_period = 2.0 * np.mean(np.diff(times))
    wn = math.sqrt(p.k_t_nm_per_rad * (1.0 / p.j_motor_kgm2 + p.gear_ratio**2 / p.j_flap_kgm2))
    assert measured_period == pytest.approx(2.0 * math.pi / wn, rel=1e-3)


def test_period_stepper_converges_through_gear_impacts():
    """The open-loop drive into the flap of the test above, by the engine's stepper: at the default
    substeps at least as close as the fixed 20 µs step, and closer with every halving."""
    finals = []
    for n in (5, 10, 20, 80):
        finals.append(advance(SimParams(substeps=n), plant.new_state(), 0.2, u=(0.0, 60.0), every=10))
    errs = [np.max(np.abs(f[:, THETA_S] - finals[-1][:, THETA_S])) for f in finals[:-1]]
    assert errs[0] < 1e-6  # rad of flap, today's bound for the fixed 20 µs step
    assert errs[1] < errs[0] and errs[2] < errs[1]


def test_a_step_is_split_at_the_contact_instant():
    """The motor closes the gap 10 µs into a 20 µs step: a step split there is far closer to a fine
    integration than one RK4 step across the kink."""
    p = SimParams(b_flap_nms_per_rad=0.0)
    kp = p.kernel_tuple()
    start = plant.new_state()
    start[OMEGA] = 10.0
    start[THETA] = p.alpha_rad - 10.0 * 10e-6
    fine = start.copy()
    for _ in range(2000):
        plant.rk4_step(kp, fine, 0.0, 0.0, 0.0, True, 1e-8)
    whole = start.copy()
    plant.rk4_step(kp, whole, 0.0, 0.0, 0.0, True, 20e-6)
    split = start.copy()
    plant.step_through_contact(kp, plant.reciprocals(kp), split, 0.0, 0.0, 0.0, 20e-6)
    assert fine[OMEGA_S] > 0.0  # the flap was hit
    err_whole = abs(whole[OMEGA_S] - fine[OMEGA_S])
    err_split = abs(split[OMEGA_S] - fine[OMEGA_S])
    assert err_split < 1e-3 * err_whole


def test_steps_per_period_keep_the_long_step_accurate_for_a_stiff_gear():
    n_smooth, n_impact = plant.steps_per_period(SimParams())
    assert (n_smooth, n_impact) == (2, 5)
    stiff = SimParams(k_t_nm_per_rad=1e5, substeps=40)  # a gear mode of 24 000 rad/s
    n_smooth, _ = plant.steps_per_period(stiff)
    mechanical, _ = stiff.plant_rates_per_s()
    assert mechanical * 1e-4 / n_smooth <= plant.SMOOTH_STEP


def test_the_short_step_is_spent_only_on_the_periods_with_a_contact_change():
    """A count, not a time: driving into the flap through repeated impacts, almost every period takes the long step."""
    p = SimParams()
    kp = p.kernel_tuple()
    q = plant.reciprocals(kp)
    n_smooth, n_impact = plant.steps_per_period(p)
    x = plant.new_state()
    kept = [plant.advance_period(kp, q, x, 0.0, 60.0, 0.0, 1e-4, n_smooth, n_impact) for _ in range(2000)]
    impacts = sum(k == n_impact for k in kept)
    assert 0 < impacts < 0.02 * len(kept)  # the gear does change contact, in under 2 % of the periods
    assert set(kept) == {n_smooth, n_impact}
