"""The gear's backlash: the true dead zone of eq. (3) and the controller's smooth model of eq. (4).

The plant uses :func:`dead_zone_torque`; only the CNFTSMC uses the smooth approximation, its
inverse (PAPER_NOTES item 12) and tau. All functions are compiled; they take scalars in SI units
at the motor side (delta = theta - eta*theta_s, motor radians).
"""

import math

from profiles.jit import njit

from . import jit_cache  # noqa: F401  (stale cached kernels dropped before numba can load them)

LN2 = math.log(2.0)


@njit(cache=True)
def dead_zone_torque(delta_rad, k_t, alpha_rad):
    """Eq. (3): torque through the gear; exactly zero inside the gap |delta| <= alpha."""
    if delta_rad > alpha_rad:
        return k_t * (delta_rad - alpha_rad)
    if delta_rad < -alpha_rad:
        return k_t * (delta_rad + alpha_rad)
    return 0.0


@njit(cache=True)
def log_cosh(z):
    """ln(cosh z) without overflow."""
    a = abs(z)
    return a + math.log1p(math.exp(-2.0 * a)) - LN2


@njit(cache=True)
def tau(delta_rad, h, alpha_rad):
    """tau(delta) of eq. (5): ln(cosh(h(delta - alpha)) / cosh(h(delta + alpha)))."""
    return log_cosh(h * (delta_rad - alpha_rad)) - log_cosh(h * (delta_rad + alpha_rad))


@njit(cache=True)
def tau_rate(delta_rad, h, alpha_rad):
    """d tau / d delta = h·(tanh(h(delta - alpha)) - tanh(h(delta + alpha)))."""
    return h * (math.tanh(h * (delta_rad - alpha_rad)) - math.tanh(h * (delta_rad + alpha_rad)))


@njit(cache=True)
def smooth_stiffness(delta_rad, k_t, alpha_rad, h):
    """d T_f / d delta (> 0): the smooth model's local stiffness."""
    return k_t * (1.0 + tau_rate(delta_rad, h, alpha_rad) / (2.0 * h))


@njit(cache=True)
def smooth_torque(delta_rad, k_t, alpha_rad, h):
    """Eq. (4): T_f = k_T·delta + k_T/(2h)·tau(delta)."""
    return smooth_torque_of_tau(delta_rad, tau(delta_rad, h, alpha_rad), k_t, h)


@njit(cache=True)
def smooth_torque_of_tau(delta_rad, tau_value, k_t, h):
    """Eq. (4) with tau(delta) already known (the CNFTSMC needs tau at the measured gap twice)."""
    return k_t * delta_rad + k_t / (2.0 * h) * tau_value


@njit(cache=True)
def smooth_torque_inverse(torque_nm, k_t, alpha_rad, h):
    """The delta with T_f(delta) = torque, in closed form (T_f is odd and strictly increasing).

    With y = T/k_T >= 0, q = exp(-2hy): delta = y + alpha + ln(((1-q) + sqrt((1-q)^2 + 4q·exp(-4h·alpha)))/2)/(2h),
    derived from e^(2hy) = u(u + a)/(a·u + 1), u = e^(2h·delta), a = e^(2h·alpha); stable for any y.
    """
    y = abs(torque_nm) / k_t
    q = math.exp(-2.0 * h * y)
    one_q = -math.expm1(-2.0 * h * y)  # 1 - q without cancellation near y = 0
    inner = 0.5 * (one_q + math.sqrt(one_q * one_q + 4.0 * q * math.exp(-4.0 * h * alpha_rad)))
    delta = y + alpha_rad + math.log(inner) / (2.0 * h)
    return delta if torque_nm >= 0.0 else -delta
