"""The EMA plant: PMSM in dq axes (eq. 1), flap (eq. 2), true dead-zone backlash (eq. 3), averaged inverter.

State vector x = [theta, omega, theta_s, omega_s, i_d, i_q] (motor rad, rad/s; flap rad, rad/s; A).
Integrated with classical RK4 at a fixed step; the voltage and the load torque are held over a step
(the inverter is averaged over a PWM period, the load simulator is far slower than the step).
"""

import math

import numpy as np
from numba import njit

from . import jit_cache  # noqa: F401  (stale cached kernels dropped before numba can load them)

from .backlash import dead_zone_torque

THETA, OMEGA, THETA_S, OMEGA_S, I_D, I_Q = range(6)
N_STATE = 6


@njit(cache=True, inline="always")
def _gear_torque(p, th, w, ths, ws):
    """Torque T_L through the gear at the motor side, eq. (3), plus optional mesh damping in contact."""
    t = dead_zone_torque(th - p.gear_ratio * ths, p.k_t_nm_per_rad, p.alpha_rad)
    if t != 0.0 and p.gear_damping_nms_per_rad != 0.0:
        t += p.gear_damping_nms_per_rad * (w - p.gear_ratio * ws)
    return t


@njit(cache=True)
def gear_torque(p, x):
    """T_L for the state vector x (what the engine logs as plant truth)."""
    return _gear_torque(p, x[THETA], x[OMEGA], x[THETA_S], x[OMEGA_S])


@njit(cache=True, inline="always")
def _rhs(p, th, w, ths, ws, i_d, i_q, u_d, u_q, t_s_nm, inverter_on):
    """dx/dt of eqs. (1)-(2) on scalars (kept in registers by the compiler)."""
    t_l = _gear_torque(p, th, w, ths, ws)
    we = p.pole_pairs * w
    t_m = 1.5 * p.pole_pairs * p.flux_wb * i_q - p.b_motor_nms_per_rad * w - t_l
    if p.friction_coulomb_nm != 0.0:  # not in the paper: Coulomb friction of motor and gear, smoothed at rest
        t_m -= p.friction_coulomb_nm * math.tanh(w / p.friction_smoothing_rad_s)
    dw = t_m / p.j_motor_kgm2
    dws = (p.gear_ratio * t_l - p.b_flap_nms_per_rad * ws - t_s_nm) / p.j_flap_kgm2
    if inverter_on:
        did = (u_d - p.r_ohm * i_d + we * p.l_h * i_q) / p.l_h
        diq = (u_q - p.r_ohm * i_q - we * p.l_h * i_d - we * p.flux_wb) / p.l_h
    else:
        did = 0.0
        diq = 0.0
    return w, dw, ws, dws, did, diq


@njit(cache=True)
def limit_voltage(u_d, u_q, v_max):
    """Averaged inverter: the dq voltage vector is limited to the circle |u| <= v_max (scaled)."""
    mag = math.sqrt(u_d * u_d + u_q * u_q)
    if mag > v_max:
        k = v_max / mag
        return u_d * k, u_q * k
    return u_d, u_q


@njit(cache=True)
def rk4_step(p, x, u_d, u_q, t_s_nm, inverter_on, dt):
    """Advance x in place by one classical RK4 step of dt (inputs held over the step)."""
    a0, a1, a2, a3, a4, a5 = x[0], x[1], x[2], x[3], x[4], x[5]
    h2 = 0.5 * dt
    k1 = _rhs(p, a0, a1, a2, a3, a4, a5, u_d, u_q, t_s_nm, inverter_on)
    k2 = _rhs(p, a0 + h2 * k1[0], a1 + h2 * k1[1], a2 + h2 * k1[2], a3 + h2 * k1[3], a4 + h2 * k1[4],
              a5 + h2 * k1[5], u_d, u_q, t_s_nm, inverter_on)
    k3 = _rhs(p, a0 + h2 * k2[0], a1 + h2 * k2[1], a2 + h2 * k2[2], a3 + h2 * k2[3], a4 + h2 * k2[4],
              a5 + h2 * k2[5], u_d, u_q, t_s_nm, inverter_on)
    k4 = _rhs(p, a0 + dt * k3[0], a1 + dt * k3[1], a2 + dt * k3[2], a3 + dt * k3[3], a4 + dt * k3[4],
              a5 + dt * k3[5], u_d, u_q, t_s_nm, inverter_on)
    s = dt / 6.0
    for i in range(N_STATE):
        x[i] += s * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    if not inverter_on:
        x[I_D] = 0.0
        x[I_Q] = 0.0


def new_state() -> np.ndarray:
    return np.zeros(N_STATE)

