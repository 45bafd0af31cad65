"""The dead zone of eq. (3), the smooth model of eq. (4), Remark 1's bound, and the closed-form inverse."""

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from sim_backend.backlash import dead_zone_torque, smooth_stiffness, smooth_torque, smooth_torque_inverse

K_T = 160.0
ALPHA = 0.02

deltas = st.floats(-1.0, 1.0, allow_nan=False)
hs = st.floats(10.0, 2000.0)
alphas = st.floats(0.0, 0.1)


@given(st.floats(-ALPHA, ALPHA))
def test_no_torque_inside_the_gap(delta):
    assert dead_zone_torque(delta, K_T, ALPHA) == 0.0


@given(st.floats(0.0, 1.0))
def test_dead_zone_is_a_spring_beyond_the_gap(extra):
    assert math.isclose(dead_zone_torque(ALPHA + extra, K_T, ALPHA), K_T * extra, abs_tol=1e-12)
    assert math.isclose(dead_zone_torque(-ALPHA - extra, K_T, ALPHA), -K_T * extra, abs_tol=1e-12)


@settings(max_examples=500)
@given(deltas, hs, alphas)
def test_remark_1_bound_on_the_smoothing_error(delta, h, alpha):
    error = dead_zone_torque(delta, K_T, alpha) - smooth_torque(delta, K_T, alpha, h)
    assert abs(error) < K_T * math.log(2.0) / (2.0 * h) * (1.0 + 1e-9)


def test_remark_1_bound_is_nearly_reached_at_the_gap_edge():
    h = 200.0
    error = dead_zone_torque(ALPHA, K_T, ALPHA) - smooth_torque(ALPHA, K_T, ALPHA, h)
    assert abs(error) > 0.99 * K_T * math.log(2.0) / (2.0 * h)


@settings(max_examples=500)
@given(deltas, st.floats(20.0, 1000.0), alphas)
def test_inverse_undoes_the_smooth_model(delta, h, alpha):
    torque = smooth_torque(delta, K_T, alpha, h)
    back = smooth_torque_inverse(torque, K_T, alpha, h)
    # the model is very flat inside the gap, so compare in torque, the well-conditioned direction
    assert math.isclose(smooth_torque(back, K_T, alpha, h), torque, rel_tol=1e-9, abs_tol=1e-9)


@given(deltas, hs)
def test_smooth_model_is_odd_and_increasing(delta, h):
    assert math.isclose(smooth_torque(-delta, K_T, ALPHA, h), -smooth_torque(delta, K_T, ALPHA, h), abs_tol=1e-9)
    assert smooth_stiffness(delta, K_T, ALPHA, h) >= 0.0  # > 0 exactly; rounds to 0 deep in the gap
