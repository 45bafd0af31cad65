"""The paper's chattering-free nonsingular fast terminal sliding-mode controller (CNFTSMC), eqs. (8)-(14).

Implemented with the corrections of docs/PAPER.md (PAPER_NOTES items 5-9): the smooth-backlash term
is eta·k_T/(2h)·tau on the load side and k_T/(2h)·tau on the motor side; the equivalent terms carry
theta_s** (resp. theta**) once; v1, v2 have the bracket of note 8. Run at the position-loop rate,
it returns i_q* (before the current limit).

The paper does not say how sigma-dot and the derivatives of theta* are got (PAPER_NOTES item 11).
Three choices decide it, each a DSP parameter so that the bench can compare them:

- ``smc_derivatives``: how theta*' and theta*'' are obtained: ``design`` (the default: a third-order
  tracking differentiator on the gap demand theta* - eta·theta_s), ``model`` (chain rule),
  ``command_filter`` or ``difference``;
- ``smc_sigma1_accel``: which flap acceleration enters sigma1-dot, and ``smc_ref_accel``: which
  enters theta*'' = eta·(flap acceleration) + ...: ``design`` (theta_s** + theta_sw, the design's own
  closed-loop equation), ``model`` (eq. (7) at the measured gap) or ``difference`` (of the encoder
  speed); ``scheme`` takes the one that belongs to ``smc_derivatives`` (design -> design,
  model and command_filter -> model, difference -> difference).

Why the model acceleration breaks the loop (docs/PAPER.md, "Ablation"): in theta*'' it makes i_q*
carry (1 + J·eta²/J_s)·T_f/K_t, so the motor gets eta²·T_f/J_s of acceleration, exactly eta times the
flap's, and the gear stiffness cancels out of the gap's own dynamics.
"""

import math

import numpy as np

from profiles.jit import njit

from . import jit_cache  # noqa: F401  (stale cached kernels dropped before numba can load them)
from .backlash import smooth_stiffness, smooth_torque_inverse, smooth_torque_of_tau, tau, tau_rate

TWO_PI = 2.0 * math.pi

(
    THETA_SW,  # filtered switching term of stage 1, rad/s² (eq. 9: theta_sw + lambda1·theta_sw' = v1)
    IQ_SW,  # filtered switching term of stage 2, rad/s² (eq. 14)
    CF_X,  # command filter: theta* filtered, its rate ('command_filter')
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
    TD_X,  # tracking differentiator on the gap demand theta* - eta·theta_s ('design'): value, rate, acceleration
    TD_V,
    TD_A,
    D1_HAT,  # slow estimate of stage 1's disturbance d1 = omega_s' - (theta_s** + theta_sw) ('blend'), rad/s²
) = range(19)
N_STATE = 19

# codes of smc_derivatives (the order of params.DERIVATIVE_SCHEMES)
SCHEME_MODEL = 0
SCHEME_COMMAND_FILTER = 1
SCHEME_DIFFERENCE = 2
SCHEME_DESIGN = 3
# codes of smc_sigma1_accel / smc_ref_accel (params.ACCEL_SOURCES)
ACCEL_SCHEME = 0
ACCEL_DESIGN = 1
ACCEL_MODEL = 2
ACCEL_DIFFERENCE = 3
ACCEL_BLEND = 4
VC_PAPER = 0
VC_INVERSE = 1
# indices into the per-run coefficients (:func:`coefficients`)
K_DIFF, K_BLEND, K_SW1, K_SW2 = range(4)


def new_state() -> np.ndarray:
    return np.zeros(N_STATE)


@njit(cache=True)
def coefficients(p, period_s):
    """The filter gains per position-loop period, constant for a run: computed once, not at every sample."""
    k = np.empty(4)
    k[K_DIFF] = 1.0 - math.exp(-TWO_PI * p.smc_diff_filter_hz * period_s)
    k[K_BLEND] = 1.0 - math.exp(-TWO_PI * p.smc_blend_hz * period_s)
    k[K_SW1] = 1.0 - math.exp(-period_s / p.smc_lambda1)
    k[K_SW2] = 1.0 - math.exp(-period_s / p.smc_lambda2)
    return k


@njit(cache=True)
def power(x, a):
    """x**a for x >= 0, with the exponents the paper's gammas give (2, 1.5, 1, 0.5) by multiplication and
    square root: a general power costs several times more, and the controller takes eight a sample."""
    if a == 2.0:
        return x * x
    if a == 1.0:
        return x
    if a == 1.5:
        return x * math.sqrt(x)
    if a == 0.5:
        return math.sqrt(x)
    return x**a


@njit(cache=True)
def sig(x, a):
    """sig^a(x) = |x|^a·sgn(x)."""
    if x > 0.0:
        return power(x, a)
    if x < 0.0:
        return -power(-x, a)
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
        sig(sigma_dot, 2.0 - gamma2) * (1.0 + beta1 * gamma1 * power(abs(sigma), gamma1 - 1.0)) / (beta2 * gamma2)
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


@njit(cache=True, inline="always")
def accel_source(choice, scheme):
    """The flap-acceleration source a choice of smc_sigma1_accel / smc_ref_accel stands for."""
    if choice != ACCEL_SCHEME:
        return choice
    if scheme == SCHEME_DESIGN:
        return ACCEL_DESIGN
    if scheme == SCHEME_DIFFERENCE:
        return ACCEL_DIFFERENCE
    return ACCEL_MODEL


@njit(cache=True, inline="always")
def flap_accel(source, p, c, t_f, omega_s, ref):
    """The flap acceleration as the chosen source estimates it, rad/s²."""
    if source == ACCEL_DESIGN:
        return ref[2] + c[THETA_SW]  # the design: omega_s' = theta_s** + theta_sw (+ d1, which sgn covers)
    if source == ACCEL_MODEL:
        return (p.gear_ratio * t_f - p.b_flap_nms_per_rad * omega_s) / p.j_flap_kgm2  # eq. (7) without d1
    if source == ACCEL_BLEND:
        # complementary: the design's acceleration above smc_blend_hz, the measured one below it, so a flap
        # that does not follow theta_sw (a false equilibrium) shows in sigma1-dot, the gear mode does not
        return ref[2] + c[THETA_SW] + c[D1_HAT]
    return c[ACC_S]


@njit(cache=True, inline="always")
def stage1(p, k, c, theta_s, omega_s, tau_delta, a_sigma, ref):
    """Eqs. (8)-(9): the flap's surface, v1, and theta*; advances the v1 filter. Returns (theta*, theta_sw').

    ``k``: :func:`coefficients`; ``tau_delta``: tau of eq. (5) at the measured gap.
    """
    eta = p.gear_ratio
    e1 = theta_s - ref[0]
    e2 = omega_s - ref[1]
    sigma1 = e1 + p.smc_lambda1 * e2
    sigma1_dot = e2 + p.smc_lambda1 * (a_sigma - ref[2])
    s1 = surface(sigma1, sigma1_dot, p.smc_beta11, p.smc_beta12, p.smc_gamma11, p.smc_gamma12)
    v1 = reaching_law(
        sigma1, sigma1_dot, s1, p.smc_beta11, p.smc_beta12, p.smc_gamma11, p.smc_gamma12, p.smc_k1, p.smc_big_k1
    )
    # the torque the gear must pass so that omega_s' = theta_s** + theta_sw (eq. 9, corrected)
    torque_demand = (p.b_flap_nms_per_rad * omega_s + p.j_flap_kgm2 * (ref[2] + c[THETA_SW])) / eta
    if int(p.smc_virtual_control) == VC_PAPER:
        # theta* = J_s/(eta k_T)(theta_eq* + theta_sw*), with tau at the measured gap (eq. 9)
        theta_star = eta * theta_s + torque_demand / p.k_t_nm_per_rad - tau_delta / (2.0 * p.smc_h)
    else:
        theta_star = eta * theta_s + smooth_torque_inverse(torque_demand, p.k_t_nm_per_rad, p.alpha_rad, p.smc_h)
    # Remark 7 low-pass filter theta_sw + lambda1·theta_sw' = v1; its rate is known exactly
    theta_sw_rate = (v1 - c[THETA_SW]) / p.smc_lambda1
    c[THETA_SW] = clamp(first_order(c[THETA_SW], v1, k[K_SW1]), p.smc_sw1_limit_rad_s2)
    c[S1] = s1
    return theta_star, theta_sw_rate


@njit(cache=True, inline="always")
def derivatives_chain_rule(p, k, c, theta_star, theta_s, omega, omega_s, delta, a_ref, theta_sw_rate, ref, period_s):
    """'model': theta* = eta·theta_s + gap*(T*), so theta*' = eta·omega_s + gap*'; T*' from theta_sw' exactly."""
    eta = p.gear_ratio
    torque_rate = (p.b_flap_nms_per_rad * a_ref + p.j_flap_kgm2 * (ref[3] + theta_sw_rate)) / eta
    if int(p.smc_virtual_control) == VC_PAPER:
        gap_rate = torque_rate / p.k_t_nm_per_rad - tau_rate(delta, p.smc_h, p.alpha_rad) * (omega - eta * omega_s) / (
            2.0 * p.smc_h
        )
    else:
        gap_rate = torque_rate / smooth_stiffness(theta_star - eta * theta_s, p.k_t_nm_per_rad, p.alpha_rad, p.smc_h)
    if c[STARTED] == 0.0:
        c[PREV_D_THETA_STAR] = gap_rate  # no difference spike on the first sample
    c[DD_THETA_STAR] = first_order(c[DD_THETA_STAR], (gap_rate - c[PREV_D_THETA_STAR]) / period_s, k[K_DIFF])
    c[PREV_D_THETA_STAR] = gap_rate
    return eta * omega_s + gap_rate, eta * a_ref + c[DD_THETA_STAR]


@njit(cache=True, inline="always")
def derivatives_command_filter(p, c, theta_star, period_s):
    """'command_filter': theta* through a critically damped second-order filter (semi-implicit Euler)."""
    if c[STARTED] == 0.0:
        c[CF_X] = theta_star
        c[CF_V] = 0.0
    wn = TWO_PI * p.smc_cmd_filter_hz
    n_sub = 4
    hs = period_s / n_sub
    for _ in range(n_sub):
        acc = wn * wn * (theta_star - c[CF_X]) - 2.0 * wn * c[CF_V]
        c[CF_V] += acc * hs
        c[CF_X] += c[CF_V] * hs
    return c[CF_X], c[CF_V], wn * wn * (theta_star - c[CF_X]) - 2.0 * wn * c[CF_V]


@njit(cache=True, inline="always")
def derivatives_difference(p, k, c, theta_star, period_s):
    """'difference': filtered backward differences of theta*."""
    if c[STARTED] == 0.0:
        c[PREV_THETA_STAR] = theta_star
    a_diff = k[K_DIFF]
    c[D_THETA_STAR] = first_order(c[D_THETA_STAR], (theta_star - c[PREV_THETA_STAR]) / period_s, a_diff)
    c[DD_THETA_STAR] = first_order(c[DD_THETA_STAR], (c[D_THETA_STAR] - c[PREV_D_THETA_STAR]) / period_s, a_diff)
    c[PREV_THETA_STAR] = theta_star
    c[PREV_D_THETA_STAR] = c[D_THETA_STAR]
    return c[D_THETA_STAR], c[DD_THETA_STAR]


@njit(cache=True, inline="always")
def derivatives_tracking(p, c, theta_star, theta_s, omega_s, a_ref, period_s):
    """'design': the gap demand theta* - eta·theta_s through a third-order tracking differentiator.

    Triple pole at -w (w = smc_td_bandwidth_rad_s). The acceleration state is updated first and held
    over the sample, then the rate and the value (semi-implicit Euler), so its acceleration is exactly
    the one-sample difference of its rate. theta*' = eta·omega_s + rate, theta*'' = eta·a_ref + accel.
    """
    eta = p.gear_ratio
    gap = theta_star - eta * theta_s
    if c[STARTED] == 0.0:
        c[TD_X] = gap
        c[TD_V] = 0.0
        c[TD_A] = 0.0
    w = p.smc_td_bandwidth_rad_s
    c[TD_A] += period_s * (w * w * w * (gap - c[TD_X]) - 3.0 * w * w * c[TD_V] - 3.0 * w * c[TD_A])
    c[TD_V] += period_s * c[TD_A]
    c[TD_X] += period_s * c[TD_V]
    return eta * omega_s + c[TD_V], eta * a_ref + c[TD_A]


@njit(cache=True, inline="always")
def stage2(p, k, c, theta_m, omega, i_q, t_f, th_star, th_star_d, th_star_dd, scheme):
    """Eqs. (12)-(14): the motor's surface, v2 and i_q* in A; advances the v2 filter."""
    e3 = theta_m - th_star
    e4 = omega - th_star_d
    k_torque = 1.5 * p.pole_pairs * p.flux_wb
    if scheme == SCHEME_DIFFERENCE:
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
    c[IQ_SW] = clamp(first_order(c[IQ_SW], v2, k[K_SW2]), p.smc_sw2_limit_rad_s2)
    c[S2] = s2
    return iq_ref


@njit(cache=True, inline="always")
def measure_accelerations(p, k, c, omega, omega_s, ref, src_sigma, src_ref, period_s):
    """The differenced accelerations, kept current whatever reads them, and the blend's slow d1 estimate."""
    if c[STARTED] == 0.0:
        c[PREV_OMEGA_S] = omega_s
        c[PREV_OMEGA] = omega
    c[ACC_S] = first_order(c[ACC_S], (omega_s - c[PREV_OMEGA_S]) / period_s, k[K_DIFF])
    c[ACC_M] = first_order(c[ACC_M], (omega - c[PREV_OMEGA]) / period_s, k[K_DIFF])
    if src_sigma == ACCEL_BLEND or src_ref == ACCEL_BLEND:
        # the blend's slow disturbance estimate: the measured acceleration's departure from the design's
        c[D1_HAT] = first_order(c[D1_HAT], c[ACC_S] - ref[2] - c[THETA_SW], k[K_BLEND])


@njit(cache=True, inline="always")
def derivatives(scheme, p, k, c, theta_star, theta_s, omega, omega_s, delta, a_ref, theta_sw_rate, ref, period_s):
    """theta* as stage 2 tracks it, and its first two derivatives, by the chosen scheme."""
    if scheme == SCHEME_DESIGN:
        th_star_d, th_star_dd = derivatives_tracking(p, c, theta_star, theta_s, omega_s, a_ref, period_s)
        return theta_star, th_star_d, th_star_dd
    if scheme == SCHEME_MODEL:
        th_star_d, th_star_dd = derivatives_chain_rule(
            p, k, c, theta_star, theta_s, omega, omega_s, delta, a_ref, theta_sw_rate, ref, period_s
        )
        return theta_star, th_star_d, th_star_dd
    if scheme == SCHEME_COMMAND_FILTER:
        return derivatives_command_filter(p, c, theta_star, period_s)
    th_star_d, th_star_dd = derivatives_difference(p, k, c, theta_star, period_s)
    return theta_star, th_star_d, th_star_dd


@njit(cache=True)
def update(p, c, theta_m, theta_s, omega, omega_s, i_q, ref, period_s):
    """One position-loop step; returns the commanded i_q* in A.

    ``ref`` holds theta_s*, its rate, acceleration and jerk; the angles and speeds are what the DSP
    measured (encoders and their filtered differences), i_q the sampled current. The kernel calls
    :func:`step` with the coefficients computed once per run.
    """
    return step(p, coefficients(p, period_s), c, theta_m, theta_s, omega, omega_s, i_q, ref, period_s)


@njit(cache=True, inline="always")
def step(p, k, c, theta_m, theta_s, omega, omega_s, i_q, ref, period_s):
    """:func:`update` with its per-run ``coefficients(p, period_s)`` given."""
    scheme = int(p.smc_derivatives)
    delta = theta_m - p.gear_ratio * theta_s
    tau_delta = tau(delta, p.smc_h, p.alpha_rad)  # the smooth model at the measured gap, used twice
    t_f = smooth_torque_of_tau(delta, tau_delta, p.k_t_nm_per_rad, p.smc_h)
    src_sigma = accel_source(int(p.smc_sigma1_accel), scheme)
    src_ref = accel_source(int(p.smc_ref_accel), scheme)
    measure_accelerations(p, k, c, omega, omega_s, ref, src_sigma, src_ref, period_s)
    # both estimates are of this sample, before stage 1 moves theta_sw
    a_sigma = flap_accel(src_sigma, p, c, t_f, omega_s, ref)
    a_ref = flap_accel(src_ref, p, c, t_f, omega_s, ref)
    theta_star, theta_sw_rate = stage1(p, k, c, theta_s, omega_s, tau_delta, a_sigma, ref)
    th_star, th_star_d, th_star_dd = derivatives(
        scheme, p, k, c, theta_star, theta_s, omega, omega_s, delta, a_ref, theta_sw_rate, ref, period_s
    )
    c[STARTED] = 1.0
    iq_ref = stage2(p, k, c, theta_m, omega, i_q, t_f, th_star, th_star_d, th_star_dd, scheme)
    c[PREV_OMEGA_S] = omega_s
    c[PREV_OMEGA] = omega
    return iq_ref
