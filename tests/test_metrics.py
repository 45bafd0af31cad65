"""Every metric on synthetic signals with a known answer."""

import math

import numpy as np
import pytest

from bench import metrics

FS = 10000.0


def second_order_step(zeta, wn, t):
    wd = wn * math.sqrt(1 - zeta**2)
    phi = math.acos(zeta)
    return 1 - np.exp(-zeta * wn * t) / math.sqrt(1 - zeta**2) * np.sin(wd * t + phi)


def test_second_order_overshoot_matches_the_formula():
    t = np.arange(0, 5, 1 / FS)
    zeta = 0.5
    info = metrics.step_info(t, second_order_step(zeta, 10.0, t), 0.0, 1.0)
    expected = 100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))  # 16.30 %
    assert info.overshoot_pct == pytest.approx(expected, rel=1e-4)


def test_first_order_rise_and_settling_times():
    tau = 0.1
    t = np.arange(0, 2, 1 / FS)
    y = 2.0 + 3.0 * (1 - np.exp(-(t - 0.5) / tau)) * (t >= 0.5)  # a step from 2 to 5 at t = 0.5 s
    info = metrics.step_info(t, y, 2.0, 5.0, t_step=0.5)
    assert info.rise_time_s == pytest.approx(tau * math.log(9), abs=2 / FS)
    assert info.settling_time_s == pytest.approx(tau * math.log(50), abs=2 / FS)
    assert info.overshoot_pct == 0.0


def test_a_response_that_never_settles_has_no_settling_time():
    t = np.arange(0, 1, 1 / FS)
    info = metrics.step_info(t, 0.5 * t, 0.0, 1.0)
    assert math.isnan(info.settling_time_s)


def test_sine_with_known_gain_and_lag():
    t = np.arange(0, 2, 1 / FS)
    f = 2.0
    ref = np.sin(2 * math.pi * f * t)
    y = 0.8 * np.sin(2 * math.pi * f * t - math.radians(30)) + 0.1
    gain, lag = metrics.gain_and_phase_lag(t, y, ref, f)
    assert gain == pytest.approx(0.8, rel=1e-9)
    assert lag == pytest.approx(30.0, abs=1e-9)


def test_hf_rms_sees_only_what_is_above_500_hz():
    t = np.arange(0, 1, 1 / FS)
    low = 3.0 * np.sin(2 * math.pi * 50 * t)
    high = 0.2 * np.sin(2 * math.pi * 1000 * t)
    assert metrics.hf_rms(low + high, FS) == pytest.approx(0.2 / math.sqrt(2), rel=1e-6)
    assert metrics.hf_rms(low, FS) < 1e-9


def test_total_variation_of_a_square_wave():
    t = np.arange(0, 1, 1 / FS)
    x = np.where(np.sin(2 * math.pi * 10 * t) >= 0, 1.0, -1.0)
    jumps = np.count_nonzero(np.diff(x))
    assert jumps == 19  # at 0.05, 0.10, ..., 0.95 s; the wave starts high at t = 0, so no jump there
    assert metrics.total_variation_per_s(t, x) == pytest.approx(19 * 2 / t[-1], rel=1e-12)


def test_gap_crossings_count_changes_of_contact_side():
    alpha = 0.02
    delta = np.array([0.03, 0.0, -0.03, -0.01, -0.03, 0.0, 0.03, 0.01, 0.03])
    assert metrics.gap_crossings(delta, alpha) == 2  # +side -> -side -> +side; touches without crossing don't count


def test_compute_gives_null_for_metrics_that_do_not_apply():
    t = np.arange(0, 1, 1 / FS)
    y = 1 - np.exp(-t / 0.05)
    zeros = np.zeros_like(t)
    sig = dict(t_s=t, theta_s_rad=y, theta_s_ref_rad=np.ones_like(t), i_q_a=zeros, i_q_ref_a=zeros,
               u_d_v=zeros, u_q_v=zeros, theta_rad=30 * y, voltage_saturated=zeros, current_saturated=zeros)
    m = metrics.compute(sig, "step", {"amplitude_rad": 1.0}, 30.0, 0.02, FS).as_dict()
    assert m["rms_error_rad"] is None and m["gain"] is None
    assert m["overshoot_pct"] == 0.0
    assert m["steady_state_error_rad"] == pytest.approx(0.0, abs=1e-6)
    assert m["limit_cycle_rad"] < 1e-6


def test_profile_limit_names_are_the_metrics():
    import dataclasses

    from profiles.model import METRIC_NAMES

    assert METRIC_NAMES == tuple(f.name for f in dataclasses.fields(metrics.Metrics))
