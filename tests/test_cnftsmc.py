"""The CNFTSMC with the paper's gains, read with the design-consistent derivative scheme (docs/PAPER.md).

Judged by settled metrics, not sample-by-sample traces: the loop's sgn switching makes trajectories
sensitive to 1e-7 perturbations, while the metrics are not (the sensitivity test below checks that).
"""

import math

import numpy as np
import pytest

from bench.simrun import run_profile
from profiles import model
from sim_backend import cnftsmc
from sim_backend.backlash import smooth_torque
from sim_backend.params import SimParams

# Bounds on the 1 rad step with the paper's gains (measured: rise 0.29 s, overshoot 0.42 %, steady-state
# error -0.8 mrad, residual 5.1 mrad; the old 'model' default never rises, error -0.82 rad, residual 0.27 rad).
RISE_S = 0.5
OVERSHOOT_PCT = 2.0
STEADY_STATE_RAD = 5e-3
LIMIT_CYCLE_RAD = 0.01


def settles(m) -> list[str]:
    """The bounds a settled 1 rad step meets; returns the ones it misses."""
    missed = []
    if not m.rise_time_s or not m.rise_time_s < RISE_S:
        missed.append(f"rise_time_s {m.rise_time_s}")
    if not m.overshoot_pct < OVERSHOOT_PCT:
        missed.append(f"overshoot_pct {m.overshoot_pct}")
    if not abs(m.steady_state_error_rad) < STEADY_STATE_RAD:
        missed.append(f"steady_state_error_rad {m.steady_state_error_rad}")
    if not m.limit_cycle_rad < LIMIT_CYCLE_RAD:
        missed.append(f"limit_cycle_rad {m.limit_cycle_rad}")
    return missed


@pytest.fixture(scope="module")
def step():
    return model.load("step")


def test_the_default_scheme_is_the_design_consistent_one():
    assert SimParams().smc_derivatives == "design"


def test_paper_gains_settle_the_1_rad_step(step):
    m = run_profile(step, SimParams(), "cnftsmc").metrics
    assert settles(m) == []


@pytest.mark.parametrize(
    "overrides",
    [
        {"smc_derivatives": "model"},  # the old default
        {"smc_sigma1_accel": "model"},  # the model acceleration in sigma1-dot only
        {"smc_ref_accel": "model"},  # ... in theta*'' only
    ],
    ids=["old-default", "model-accel-in-sigma1", "model-accel-in-theta-ddot"],
)
def test_the_model_acceleration_anywhere_breaks_the_loop(step, overrides):
    """The ablation of docs/PAPER.md, as a test: each of these fails every step bound but the overshoot."""
    m = run_profile(step, SimParams().with_overrides(overrides), "cnftsmc").metrics
    assert abs(m.steady_state_error_rad) > 0.1, m


@pytest.mark.parametrize(
    "overrides",
    [{"substeps": 10.0}, {"smc_k1": 120.0 * (1 + 1e-7)}, {"current_noise_a": 0.02}],
    ids=["half-step", "gain-1e-7", "current-noise"],
)
def test_convergence_is_robust_to_small_perturbations(step, overrides):
    """Halving the integration step, a 1e-7 change of a gain or sensor noise move the trajectory, not the verdict."""
    m = run_profile(step, SimParams().with_overrides(overrides), "cnftsmc").metrics
    assert settles(m) == []


@pytest.mark.parametrize("td_rad_s", [1000.0, 2000.0])
def test_two_to_four_times_the_differentiator_bandwidth_still_settles(step, td_rad_s):
    m = run_profile(step, SimParams(smc_td_bandwidth_rad_s=td_rad_s), "cnftsmc").metrics
    assert settles(m) == []


def test_half_the_differentiator_bandwidth_grows_the_limit_cycle(step):
    nominal = run_profile(step, SimParams(), "cnftsmc").metrics
    half = run_profile(step, SimParams(smc_td_bandwidth_rad_s=250.0), "cnftsmc").metrics
    assert half.limit_cycle_rad > 10 * nominal.limit_cycle_rad


def test_sinusoid_inside_the_envelope_is_tracked():
    """0.3 rad at 2 Hz (inside the voltage envelope): gain near 1, a lag of a few degrees."""
    prof = model.from_dict({"name": "feasible", "duration_s": 2.0,
                            "reference": {"kind": "sinusoid", "amplitude_rad": 0.3, "frequency_hz": 2.0}})
    m = run_profile(prof, SimParams(), "cnftsmc").metrics
    assert m.gain == pytest.approx(1.0, abs=0.02)
    assert abs(m.phase_lag_deg) < 3.0
    assert m.rms_error_rad < 0.01
    assert m.voltage_saturated_frac == 0.0


def test_tracking_differentiator_acceleration_is_the_difference_of_its_rate():
    """'design': the TD's acceleration is held over the sample, so a = (v_k - v_(k-1))/T exactly; and its
    rate is the signal's rate through w³/(s + w)³, the continuous triple pole it discretises."""
    params = SimParams()
    m = params.dsp_view().kernel_tuple()
    c = cnftsmc.new_state()
    period = 1.0 / params.position_loop_hz
    f_hz, amp = 7.0, 0.05
    n = 5000
    t = np.arange(n) * period
    rates, accels = np.empty(n), np.empty(n)
    for k in range(n):
        cnftsmc.derivatives_tracking(m, c, amp * math.sin(2 * math.pi * f_hz * t[k]), 0.0, 0.0, 0.0, period)
        c[cnftsmc.STARTED] = 1.0
        rates[k], accels[k] = c[cnftsmc.TD_V], c[cnftsmc.TD_A]
    np.testing.assert_allclose(np.diff(rates) / period, accels[1:], rtol=1e-9, atol=1e-9)
    w = 2 * math.pi * f_hz
    h = (params.smc_td_bandwidth_rad_s / (1j * w + params.smc_td_bandwidth_rad_s)) ** 3
    expected = amp * w * abs(h) * np.cos(w * t + np.angle(h))
    settled = t > 0.1  # ten time constants of the triple pole
    assert np.max(np.abs(rates[settled] - expected[settled])) < 0.02 * amp * w


def _gap_acceleration_slope(ref_accel: str) -> float:
    """d(gap'')/d(gap) at one controller step, in contact: how the gap's dynamics depend on its own deflection.

    The controller is run on a steady state in contact, then the motor angle is nudged; the motor and
    flap accelerations that the commanded i_q* and the gear torque give (the controller's own smooth
    model stands for the gear) yield the gap acceleration theta'' - eta·theta_s''.
    """
    p = SimParams(smc_sigma1_accel="design", smc_ref_accel=ref_accel)
    m = p.kernel_tuple()
    eta, k_t, alpha, h = p.gear_ratio, p.k_t_nm_per_rad, p.alpha_rad, p.smc_h
    period = 1.0 / p.position_loop_hz
    ref = np.array([0.5, 0.0, 0.0, 0.0])
    theta_s = 0.5
    gap0 = alpha + 0.01  # in contact, 0.01 rad past the gap
    c0 = cnftsmc.new_state()
    for _ in range(50):  # settle the filters on a steady state
        cnftsmc.update(m, c0, eta * theta_s + gap0, theta_s, 0.0, 0.0, 0.0, ref, period)
    k_torque = p.torque_constant_nm_per_a

    def gap_accel(gap):
        c = c0.copy()
        iq = cnftsmc.update(m, c, eta * theta_s + gap, theta_s, 0.0, 0.0, 0.0, ref, period)
        t_f = smooth_torque(gap, k_t, alpha, h)
        motor = (k_torque * iq - t_f) / p.j_motor_kgm2
        flap = eta * t_f / p.j_flap_kgm2
        return motor - eta * flap

    d = 1e-5
    return (gap_accel(gap0 + d) - gap_accel(gap0 - d)) / (2 * d)


def test_the_model_acceleration_cancels_the_gear_stiffness_from_the_gap_dynamics():
    """The algebra of docs/PAPER.md: with the model's flap acceleration in theta*'', i_q* carries
    (1 + J·eta²/J_s)·T_f/K_t, the motor gets eta times the flap's acceleration and the gear's restoring
    stiffness -eta²·k_T/J_s leaves gap''. With the design's acceleration it stays."""
    p = SimParams()
    restoring = -p.gear_ratio**2 * p.k_t_nm_per_rad / p.j_flap_kgm2  # -3.6e5 1/s²
    design = _gap_acceleration_slope("design")
    cancelled = _gap_acceleration_slope("model")
    assert design == pytest.approx(restoring, rel=0.05)
    assert abs(cancelled) < 0.05 * abs(restoring)


def test_the_chain_rule_scheme_has_no_first_sample_spike():
    """'model': the previous gap rate starts at the first sample's, not at 0 (a 1/T spike in theta*'')."""
    p = SimParams(smc_derivatives="model")
    c = cnftsmc.new_state()
    ref = np.array([1.0, 0.0, 0.0, 0.0])  # a 1 rad error: v1, theta_sw' and so the gap rate are far from 0
    cnftsmc.update(p.kernel_tuple(), c, 0.0, 0.0, 0.0, 0.0, 0.0, ref, 1.0 / p.position_loop_hz)
    assert c[cnftsmc.PREV_D_THETA_STAR] != 0.0
    assert c[cnftsmc.DD_THETA_STAR] == 0.0


def _final_errors(overrides: dict, phases) -> np.ndarray:
    step = model.load("step")
    return np.array([
        run_profile(step, SimParams().with_overrides({**overrides, "enc_motor_phase_counts": pm,
                                                       "enc_flap_phase_counts": ps}), "cnftsmc").metrics.steady_state_error_rad
        for pm, ps in phases
    ])


def test_where_the_encoder_zero_sits_moves_the_design_scheme_s_end_point_and_blend_narrows_it():
    """docs/PAPER.md, "Encoder zero phases": with the paper's theta* (tau at the measured gap) stage 2 cannot see
    the motor inside the gap, and stage 1 with the commanded acceleration has false equilibria; a reading biased
    by a fraction of a count picks one. The measured acceleration below 5 Hz ('blend') narrows the band."""
    phases = [(0.144, 0.949), (0.550, 0.028), (0.330, 0.788), (0.750, 0.280)]  # four of the page's draws
    design = _final_errors({}, phases)
    blend = _final_errors({"smc_sigma1_accel": "blend"}, phases)
    assert np.max(np.abs(design)) > 0.1
    assert np.max(np.abs(blend)) < np.max(np.abs(design)) / 3
