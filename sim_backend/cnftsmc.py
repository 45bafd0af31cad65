"""The paper's chattering-free nonsingular fast terminal sliding-mode controller (CNFTSMC), eqs. (8)-(14).

Implemented with the corrections of docs/PAPER.md (PAPER_NOTES items 5-9): the smooth-backlash term
is eta·k_T/(2h)·tau on the load side and k_T/(2h)·tau on the motor side; the equivalent terms carry
theta_s** (resp. theta**) once; v1, v2 have the bracket of note 8. Run at the position-loop rate,
it returns i_q* (before the current limit). How sigma-dot and the derivatives of theta* are got is
the option ``smc_derivatives`` (PAPER_NOTES item 11); theta* itself is ``smc_virtual_control``.
"""

import math

import numpy as np
from numba import njit

from .backlash import smooth_stiffness, smooth_torque, smooth_torque_inverse, tau, tau_rate

TWO_PI = 2.0 * math.pi

(
    THETA_SW,  # filtered switching term of stage 1, rad/s² (eq. 9: theta_sw + lambda1·theta_sw' = v1)
    IQ_SW,  # filtered switching term of stage 2, rad/s² (eq. 14)
    CF_X,  # command filter: theta* filtered, its rate ('model')
    CF_V,
    PREV_OMEGA_S,  # previous speeds and filtered accelerations ('difference')
    PREV_OMEGA,
    ACC_S,
    ACC_M,
    PREV_THETA_STAR,
    D_THETA_STAR,
    PREV_D_THETA_STAR,
    DD_THETA_STAR,
    S1,
    S2,
    STARTED,
) = range(15)
N_STATE = 15

SCHEME_MODEL = 0
SCHEME_COMMAND_FILTER = 1
SCHEME_DIFFERENCE = 2
VC_PAPER = 0
VC_INVERSE = 1


def new_state() -> np.ndarray:
    return np.zeros(N_STATE)


@njit(cache=True)
def sig(x, a):
    """sig^a(x) = |x|^a·sgn(x)."""
    if x > 0.0:
        return x**a
    if x < 0.0:
        return -((-x) ** a)
    return 0.0


@njit(cache=True)
def sgn(x):
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


@njit(cache=True)
def reaching_law(sigma, sigma_dot, s, beta1, beta2, gamma1, gamma2, k, big_k):
    """v of eqs. (9)/(14) with the bracket of PAPER_NOTES item 8."""
    return -(
        sig(sigma_dot, 2.0 - gamma2) * (1.0 + beta1 * gamma1 * abs(sigma) ** (gamma1 - 1.0)) / (beta2 * gamma2)
        + k * s
        + big_k * sgn(s)
    )


@njit(cache=True)
def surface(sigma, sigma_dot, beta1, beta2, gamma1, gamma2):
    """Eqs. (8)/(13): s = sigma + beta1·sig^gamma1(sigma) + beta2·sig^gamma2(sigma_dot)."""
    return sigma + beta1 * sig(sigma, gamma1) + beta2 * sig(sigma_dot, gamma2)


@njit(cache=True)
def clamp(x, limit):
    """Anti-windup of a filtered switching term: |x| <= limit, no limit when limit <= 0."""
    if limit <= 0.0:
        return x
    return min(max(x, -limit), limit)


@njit(cache=True)
def first_order(state, target, a):
    return state + a * (target - state)


@njit(cache=True)
def update(p, c, theta_m, theta_s, omega, omega_s, i_q, ref, period_s):
    """One position-loop step; returns the commanded i_q* in A.

    ``ref`` holds theta_s*, its rate, acceleration and jerk; the angles and speeds are what the DSP
    measured (encoders and their filtered differences), i_q the sampled current.
    """
    eta = p.gear_ratio
    k_t = p.k_t_nm_per_rad
    h = p.smc_h
    alpha = p.alpha_rad
    scheme = int(p.smc_derivatives)
    delta = theta_m - eta * theta_s
    t_f = smooth_torque(delta, k_t, alpha, h)
    if c[STARTED] == 0.0:
        c[PREV_OMEGA_S] = omega_s
        c[PREV_OMEGA] = omega
    a_diff = 1.0 - math.exp(-TWO_PI * p.smc_diff_filter_hz * period_s)

    # ---- stage 1: the flap (driven subsystem), eqs. (8)-(9)
    e1 = theta_s - ref[0]
    e2 = omega_s - ref[1]
    if scheme != SCHEME_DIFFERENCE:
        acc_s = (eta * t_f - p.b_flap_nms_per_rad * omega_s) / p.j_flap_kgm2  # eq. (7) without d1
    else:
        c[ACC_S] = first_order(c[ACC_S], (omega_s - c[PREV_OMEGA_S]) / period_s, a_diff)
        acc_s = c[ACC_S]
    sigma1 = e1 + p.smc_lambda1 * e2
    sigma1_dot = e2 + p.smc_lambda1 * (acc_s - ref[2])
    s1 = surface(sigma1, sigma1_dot, p.smc_beta11, p.smc_beta12, p.smc_gamma11, p.smc_gamma12)
    v1 = reaching_law(
        sigma1, sigma1_dot, s1, p.smc_beta11, p.smc_beta12, p.smc_gamma11, p.smc_gamma12, p.smc_k1, p.smc_big_k1
    )
    # the torque the gear must pass so that omega_s' = theta_s** + theta_sw (eq. 9, corrected)
    torque_demand = (p.b_flap_nms_per_rad * omega_s + p.j_flap_kgm2 * (ref[2] + c[THETA_SW])) / eta
    if int(p.smc_virtual_control) == VC_PAPER:
        # theta* = J_s/(eta k_T)(theta_eq* + theta_sw*), with tau at the measured gap (eq. 9)
        theta_star = eta * theta_s + torque_demand / k_t - tau(delta, h, alpha) / (2.0 * h)
    else:
        theta_star = eta * theta_s + smooth_torque_inverse(torque_demand, k_t, alpha, h)
    # Remark 7 low-pass filter theta_sw + lambda1·theta_sw' = v1; its rate is known exactly
    theta_sw_rate = (v1 - c[THETA_SW]) / p.smc_lambda1
    c[THETA_SW] = clamp(first_order(c[THETA_SW], v1, 1.0 - math.exp(-period_s / p.smc_lambda1)), p.smc_sw1_limit_rad_s2)

    # ---- derivatives of theta*
    if c[STARTED] == 0.0:
        c[CF_X] = theta_star
        c[CF_V] = 0.0
        c[PREV_THETA_STAR] = theta_star
        c[STARTED] = 1.0
    if scheme == SCHEME_MODEL:
        # chain rule: theta* = eta·theta_s + gap*(T*), so theta*' = eta·omega_s + gap*'; the flap
        # acceleration comes from the model at the measured gap (no lag), T*' from theta_sw' above.
        torque_rate = (p.b_flap_nms_per_rad * acc_s + p.j_flap_kgm2 * (ref[3] + theta_sw_rate)) / eta
        if int(p.smc_virtual_control) == VC_PAPER:
            gap_rate = torque_rate / k_t - tau_rate(delta, h, alpha) * (omega - eta * omega_s) / (2.0 * h)
        else:
            gap_rate = torque_rate / smooth_stiffness(theta_star - eta * theta_s, k_t, alpha, h)
        c[DD_THETA_STAR] = first_order(c[DD_THETA_STAR], (gap_rate - c[PREV_D_THETA_STAR]) / period_s, a_diff)
        c[PREV_D_THETA_STAR] = gap_rate
        th_star = theta_star
        th_star_d = eta * omega_s + gap_rate
        th_star_dd = eta * acc_s + c[DD_THETA_STAR]
    elif scheme == SCHEME_COMMAND_FILTER:
        wn = TWO_PI * p.smc_cmd_filter_hz
        n_sub = 4
        hs = period_s / n_sub
        for _ in range(n_sub):  # critically damped second-order command filter, semi-implicit Euler
            acc = wn * wn * (theta_star - c[CF_X]) - 2.0 * wn * c[CF_V]
            c[CF_V] += acc * hs
            c[CF_X] += c[CF_V] * hs
        th_star = c[CF_X]
        th_star_d = c[CF_V]
        th_star_dd = wn * wn * (theta_star - c[CF_X]) - 2.0 * wn * c[CF_V]
    else:
        c[D_THETA_STAR] = first_order(c[D_THETA_STAR], (theta_star - c[PREV_THETA_STAR]) / period_s, a_diff)
        c[DD_THETA_STAR] = first_order(
            c[DD_THETA_STAR], (c[D_THETA_STAR] - c[PREV_D_THETA_STAR]) / period_s, a_diff
        )
        c[PREV_THETA_STAR] = theta_star
        c[PREV_D_THETA_STAR] = c[D_THETA_STAR]
        th_star = theta_star
        th_star_d = c[D_THETA_STAR]
        th_star_dd = c[DD_THETA_STAR]

    # ---- stage 2: the motor (driving subsystem), eqs. (12)-(14)
    e3 = theta_m - th_star
    e4 = omega - th_star_d
    k_torque = 1.5 * p.pole_pairs * p.flux_wb
    if scheme == SCHEME_DIFFERENCE:
        c[ACC_M] = first_order(c[ACC_M], (omega - c[PREV_OMEGA]) / period_s, a_diff)
        acc_m = c[ACC_M]
    elif p.smc_motor_accel_measured != 0.0:
        acc_m = (k_torque * i_q - p.b_motor_nms_per_rad * omega - t_f) / p.j_motor_kgm2  # eq. (7) without d2
    else:
        # the design's assumption (PAPER_NOTES 5): i_q follows i_q*, so omega' - theta** = i_qsw
        acc_m = th_star_dd + c[IQ_SW]
    sigma2 = e3 + p.smc_lambda2 * e4
    sigma2_dot = e4 + p.smc_lambda2 * (acc_m - th_star_dd)
    s2 = surface(sigma2, sigma2_dot, p.smc_beta21, p.smc_beta22, p.smc_gamma21, p.smc_gamma22)
    v2 = reaching_law(
        sigma2, sigma2_dot, s2, p.smc_beta21, p.smc_beta22, p.smc_gamma21, p.smc_gamma22, p.smc_k2, p.smc_big_k2
    )
    # i_qeq* = -J^-1(eta k_T theta_s - k_T theta - B omega - k_T/(2h) tau) + theta** = (T_f + B omega)/J + theta**
    iq_eq = (t_f + p.b_motor_nms_per_rad * omega) / p.j_motor_kgm2 + th_star_dd
    iq_ref = p.j_motor_kgm2 / k_torque * (iq_eq + c[IQ_SW])  # (2/3)·J/(p phi_f)·(...)
    c[IQ_SW] = clamp(first_order(c[IQ_SW], v2, 1.0 - math.exp(-period_s / p.smc_lambda2)), p.smc_sw2_limit_rad_s2)

    c[PREV_OMEGA_S] = omega_s
    c[PREV_OMEGA] = omega
    c[S1] = s1
    c[S2] = s2
    return iq_ref
