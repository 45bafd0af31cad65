"""BINV (sim_backend/binv.py): each part against an oracle of its own, then the claims it was built for."""

import math

import numpy as np
import pytest

from bench.metrics import gap_crossings
from bench.simrun import run_profile
from profiles import model
from sim_backend import binv
from sim_backend.errors import ParameterError
from sim_backend.params import SimParams

PERIOD_S = 1.0 / SimParams().position_loop_hz
FLAP_COUNT_RAD = 2.0 * math.pi / SimParams().enc_flap_counts


def _generator(ref_of_t, duration_s, params=None, start=None):
    p = (params or SimParams()).dsp_view().kernel_tuple()
    c = binv.new_state()
    if start is not None:
        c[binv.GEN_X], c[binv.GEN_V], c[binv.GEN_A] = start
    out = []
    for k in range(int(round(duration_s / PERIOD_S))):
        ref = np.array(ref_of_t(k * PERIOD_S))
        binv.generator_step(p, c, ref, PERIOD_S)
        out.append((ref[0], c[binv.GEN_X], c[binv.GEN_V], c[binv.GEN_A]))
    return np.array(out)


def _sine(amp, f):
    w = 2 * math.pi * f
    return lambda t: (amp * math.sin(w * t), amp * w * math.cos(w * t), -amp * w * w * math.sin(w * t),
                      -amp * w**3 * math.cos(w * t))


def test_a_smooth_reference_passes_the_generator_without_lag():
    # started on the reference, the error filter has nothing to filter: only the Euler step's error remains
    # (the state after a step is the trajectory at the next sample: compare it with the reference there)
    run = _generator(_sine(0.3, 2.0), 1.0, start=(0.0, 0.3 * 4 * math.pi, 0.0))
    assert np.max(np.abs(run[:-1, 1] - run[1:, 0])) < 2e-4 * 0.3  # semi-implicit Euler: 2e-3 * 0.3


@pytest.mark.parametrize("amp", [0.1, 1.0, 5.0])
def test_a_step_through_the_generator_is_monotone_and_within_the_drive_s_limits(amp):
    p = SimParams()
    run = _generator(lambda t: (amp, 0.0, 0.0, 0.0), 3.0)
    x, v, a = run[:, 1], run[:, 2], run[:, 3]
    assert np.all(np.diff(x) >= -1e-12) and x.max() <= amp * (1 + 1e-9)  # no overshoot by construction
    assert abs(x[-1] - amp) < 1e-6 * amp
    assert np.max(np.abs(v)) <= p.binv_traj_speed_limit_rad_s * (1 + 1e-6)
    assert np.max(np.abs(a)) <= p.binv_traj_accel_limit_rad_s2 * (1 + 1e-6)
    # a large step is limited by the speed: it takes at least amp / v_max
    if amp == 5.0:
        assert np.argmax(x > 0.9 * amp) * PERIOD_S > 0.9 * amp / p.binv_traj_speed_limit_rad_s


def test_the_flank_changes_only_past_the_threshold_the_other_way():
    p = SimParams().dsp_view().kernel_tuple()
    c = binv.new_state()
    c[binv.SIDE] = 1.0
    th = p.binv_side_threshold_nm
    for torque, side in ((-0.5 * th, 1.0), (0.0, 1.0), (-1.5 * th, -1.0), (0.5 * th, -1.0), (1.5 * th, 1.0)):
        binv.choose_side(p, c, torque, 0.0)
        assert c[binv.SIDE] == side
    # the predicted torque decides: a torque falling fast changes flank before it is negative
    binv.choose_side(p, c, 0.5 * th, -2.0 * th / p.binv_side_lead_s)
    assert c[binv.SIDE] == -1.0


def _profile(kind, amp, load=None, duration_s=2.0):
    d = {"name": "t", "duration_s": duration_s, "reference": {"kind": kind, "amplitude_rad": amp}}
    if kind == "sinusoid":
        d["reference"]["frequency_hz"] = 2.0
    if load:
        d["load"] = load
    return model.from_dict(d)


def test_the_load_observer_finds_a_constant_load_torque():
    # the physics as the oracle: at rest against a constant torque, the estimate is the applied torque
    out = run_profile(_profile("step", 0.2, {"kind": "constant", "torque_nm": 20.0}), SimParams(), "binv", 10000.0)
    tail = out.result["t_s"] > 1.5
    assert np.mean(out.result["ctrl_a"][tail]) == pytest.approx(20.0, rel=0.02)
    assert np.mean(out.result["load_torque_nm"][tail]) == pytest.approx(20.0)


@pytest.mark.parametrize("readout, within", [(300.0, 0.02), (0.0, 0.15)])
def test_the_load_observer_follows_a_spring_load_in_gain_and_phase(readout, within):
    # the load simulator's torque as the oracle: fitted as gain·load + lead·(its rate), the estimate's gain is 1
    # within 2 % with the readout; without it, the disturbance state alone is 1 + 6·(w/L)² high (12 % at 2 Hz)
    prof = _profile("sinusoid", 0.3, {"kind": "spring", "stiffness_nm_per_rad": 50.0})
    r = run_profile(prof, SimParams().with_overrides({"binv_observer_readout_rad_s": readout}), "binv", 10000.0).result
    tail = r["t_s"] > 0.5
    load = r["load_torque_nm"][tail]
    rate = np.gradient(load, r["t_s"][tail])
    (gain, lead), *_ = np.linalg.lstsq(np.c_[load, rate], r["ctrl_a"][tail], rcond=None)
    if readout:
        assert abs(gain - 1.0) < within and abs(lead) < 2e-3  # s: a 2 ms lag or lead is 1.4° at 2 Hz
    else:
        assert 0.05 < gain - 1.0 < within  # the bias the readout removes, so that the test above can fail


def test_against_a_load_the_motor_presses_the_loaded_flank_and_the_flap_holds():
    out = run_profile(_profile("step", 0.5, {"kind": "constant", "torque_nm": 20.0}), SimParams(), "binv", 10000.0)
    r, p = out.result, SimParams()
    tail = r["t_s"] > 1.5
    gap = r["theta_true_rad"][tail] - p.gear_ratio * r["theta_s_true_rad"][tail]
    assert np.all(gap > p.alpha_rad)  # in contact on the driving flank, never back across the gap
    # the flap holds where the deadband leaves it: the excess of the estimate beyond the band is fed forward, so
    # the band's torque is missing and the motor-position PD (no integrator) holds it with a position error
    stiffness = (p.j_motor_kgm2 + p.j_flap_kgm2 / p.gear_ratio**2) * p.binv_motor_bandwidth_rad_s**2
    short_rad = p.binv_load_deadband_nm / p.gear_ratio / stiffness / p.gear_ratio
    assert abs(out.metrics.steady_state_error_rad + short_rad) < FLAP_COUNT_RAD


@pytest.mark.parametrize("amp", [1.0, 0.1])
def test_a_step_settles_without_overshoot_or_limit_cycle(amp):
    out = run_profile(_profile("step", amp), SimParams(), "binv", 10000.0)
    m, r = out.metrics, out.result
    assert m.overshoot_pct <= 100 * FLAP_COUNT_RAD / amp
    assert m.limit_cycle_rad < 1e-4
    tail = r["t_s"] >= r["t_s"][-1] - 0.5
    assert gap_crossings(r["theta_rad"][tail] - 30.0 * r["theta_s_rad"][tail], SimParams().alpha_rad) <= 1
    assert m.settling_time_s < 0.5


def test_a_sinusoid_is_tracked_better_than_by_the_pid_with_feed_forward():
    prof = _profile("sinusoid", 0.3)
    ours = run_profile(prof, SimParams(), "binv", 10000.0).metrics
    pid = run_profile(prof, SimParams(), "pid", 10000.0).metrics
    assert ours.rms_error_rad < pid.rms_error_rad
    assert abs(ours.phase_lag_deg) < abs(pid.phase_lag_deg)
    assert ours.chattering_a_per_s < pid.chattering_a_per_s


def test_near_the_flap_s_resonance_with_a_spring_the_sinusoid_is_tracked_better_than_by_the_pid():
    # J_s = 0.34 kg·m² (plant and model): J_s·(2π·2 Hz)² is 54 N·m/rad against the spring's 50, so the gear passes
    # at most 0.4 N·m on a 0.1 rad sinusoid; the deadband held on the moving reference (fade 0) takes 0.5 N·m
    # off the load estimate and chooses the flank on that, and the flap floats across the gap
    prof = _profile("sinusoid", 0.1, {"kind": "spring", "stiffness_nm_per_rad": 50.0})
    plant = SimParams().with_overrides({"j_flap_kgm2": 0.34})
    pid = run_profile(prof, plant, "pid", 10000.0).metrics
    ours = run_profile(prof, plant, "binv", 10000.0).metrics
    held = run_profile(prof, plant.with_overrides({"binv_deadband_fade_rad_s": 0.0}), "binv", 10000.0).metrics
    assert ours.rms_error_rad < pid.rms_error_rad and abs(ours.phase_lag_deg) < abs(pid.phase_lag_deg)
    assert held.rms_error_rad > pid.rms_error_rad


def test_closer_to_the_resonance_the_flap_s_own_encoder_keeps_the_tracking_better_than_the_pid_s():
    # J_s = 0.335 kg·m²: J_s·(2π·2 Hz)² is 52.9 N·m/rad against the spring's 50, and the torque the flap needs is
    # within the load estimate's error: the flank chosen from it lets the flap float across the gap (2·alpha/eta,
    # 1.3 mrad) unless the flap's error moves the motor's face after it (binv_flap_kp)
    prof = _profile("sinusoid", 0.1, {"kind": "spring", "stiffness_nm_per_rad": 50.0})
    plant = SimParams().with_overrides({"j_flap_kgm2": 0.335})
    pid = run_profile(prof, plant, "pid", 10000.0).metrics
    ours = run_profile(prof, plant, "binv", 10000.0).metrics
    torque_only = run_profile(prof, plant.with_overrides({"binv_flap_kp": 0.0}), "binv", 10000.0).metrics
    assert ours.rms_error_rad < pid.rms_error_rad and abs(ours.phase_lag_deg) < abs(pid.phase_lag_deg)
    assert torque_only.rms_error_rad > pid.rms_error_rad


def test_the_flap_correction_does_nothing_while_the_reference_holds_still():
    # a step's reference has no rate: the motor's face is not moved after a free flap at rest (a kick would follow)
    prof = _profile("step", 0.1, duration_s=0.5)
    runs = [run_profile(prof, SimParams().with_overrides({"binv_flap_kp": kp}), "binv", 10000.0).result
            for kp in (0.0, 0.8)]
    assert np.array_equal(runs[0]["i_q_ref_a"], runs[1]["i_q_ref_a"])
    sine = _profile("sinusoid", 0.1, duration_s=0.5)
    moved = [run_profile(sine, SimParams().with_overrides({"binv_flap_kp": kp}), "binv", 10000.0).result
             for kp in (0.0, 0.8)]
    assert not np.array_equal(moved[0]["i_q_ref_a"], moved[1]["i_q_ref_a"])


def test_held_against_the_spring_the_motor_s_encoder_counts_do_not_chatter_through_the_damping_term():
    # a plant of the Monte Carlo (draw 429 of studies/binv_mc.toml's first table) whose held motor sits where its
    # encoder's reading flips: each flip is a speed spike through the position loop's damping term, which the
    # second low-pass at rest (binv_speed_filter_hz) takes out; the i_q* variation is then below the PID's
    plant = SimParams().with_overrides({"k_t_nm_per_rad": 159.27, "alpha_rad": 0.02149, "j_flap_kgm2": 0.4792,
                                        "j_motor_kgm2": 3.0347e-4, "enc_flap_phase_counts": 0.5122,
                                        "enc_motor_phase_counts": 0.9614})
    prof = _profile("step", 1.0, {"kind": "spring", "stiffness_nm_per_rad": 50.0})
    pid = run_profile(prof, plant, "pid", 10000.0).metrics
    ours = run_profile(prof, plant, "binv", 10000.0).metrics
    unfiltered = run_profile(prof, plant.with_overrides({"binv_speed_filter_hz": 0.0}), "binv", 10000.0).metrics
    assert ours.chattering_a_per_s < pid.chattering_a_per_s and ours.hf_current_rms_a < pid.hf_current_rms_a
    assert unfiltered.chattering_a_per_s > pid.chattering_a_per_s


def test_the_gap_differentiator_is_refused_where_its_step_would_be_unstable():
    with pytest.raises(ParameterError, match="binv_gap_bandwidth_rad_s must be at most"):
        SimParams().with_overrides({"binv_gap_bandwidth_rad_s": 3000.0})


def test_the_chunked_run_equals_the_whole_one():
    from bench.simrun import scenario_for
    from sim_backend.engine import Simulation

    prof = _profile("sinusoid", 0.1, {"kind": "spring", "stiffness_nm_per_rad": 50.0}, duration_s=0.3)
    whole = Simulation(SimParams(), "binv", scenario_for(prof)).advance(3000)
    sim = Simulation(SimParams(), "binv", scenario_for(prof))
    parts = np.concatenate([sim.advance(n) for n in (1, 999, 1000, 1000)], axis=1)
    assert np.array_equal(whole, parts)
