"""The EMA plant: PMSM in dq axes (eq. 1), flap (eq. 2), true dead-zone backlash (eq. 3), averaged inverter.

State vector x = [theta, omega, theta_s, omega_s, i_d, i_q] (motor rad, rad/s; flap rad, rad/s; A).
Integrated with classical RK4 at a fixed step; the voltage and the load torque are held over a step
(the inverter is averaged over a PWM period, the load simulator is far slower than the step).
"""

import math

import numpy as np
from numba import njit

from .backlash import dead_zone_torque

THETA, OMEGA, THETA_S, OMEGA_S, I_D, I_Q = range(6)
N_STATE = 6


@njit(cache=True)
def gear_torque(p, x):
    """Torque T_L through the gear at the motor side, eq. (3), plus optional mesh damping in contact."""
    delta = x[THETA] - p.gear_ratio * x[THETA_S]
    t = dead_zone_torque(delta, p.k_t_nm_per_rad, p.alpha_rad)
    if t != 0.0 and p.gear_damping_nms_per_rad != 0.0:
        t += p.gear_damping_nms_per_rad * (x[OMEGA] - p.gear_ratio * x[OMEGA_S])
    return t


@njit(cache=True)
def derivatives(p, x, u_d, u_q, t_s_nm, inverter_on, dx):
    """dx/dt of eqs. (1)-(2). With the inverter off (switches open) the currents are held at zero."""
    t_l = gear_torque(p, x)
    we = p.pole_pairs * x[OMEGA]
    dx[THETA] = x[OMEGA]
    dx[OMEGA] = (1.5 * p.pole_pairs * p.flux_wb * x[I_Q] - p.b_motor_nms_per_rad * x[OMEGA] - t_l) / p.j_motor_kgm2
    dx[THETA_S] = x[OMEGA_S]
    dx[OMEGA_S] = (p.gear_ratio * t_l - p.b_flap_nms_per_rad * x[OMEGA_S] - t_s_nm) / p.j_flap_kgm2
    if inverter_on:
        dx[I_D] = (u_d - p.r_ohm * x[I_D] + we * p.l_h * x[I_Q]) / p.l_h
        dx[I_Q] = (u_q - p.r_ohm * x[I_Q] - we * p.l_h * x[I_D] - we * p.flux_wb) / p.l_h
    else:
        dx[I_D] = 0.0
        dx[I_Q] = 0.0


@njit(cache=True)
def limit_voltage(u_d, u_q, v_max):
    """Averaged inverter: the dq voltage vector is limited to the circle |u| <= v_max (scaled)."""
    mag = math.sqrt(u_d * u_d + u_q * u_q)
    if mag > v_max:
        k = v_max / mag
        return u_d * k, u_q * k
    return u_d, u_q


@njit(cache=True)
def rk4_step(p, x, u_d, u_q, t_s_nm, inverter_on, dt, work):
    """Advance x in place by one RK4 step of dt; ``work`` is a (5, 6) scratch array."""
    k1 = work[0]
    k2 = work[1]
    k3 = work[2]
    k4 = work[3]
    xt = work[4]
    derivatives(p, x, u_d, u_q, t_s_nm, inverter_on, k1)
    for i in range(N_STATE):
        xt[i] = x[i] + 0.5 * dt * k1[i]
    derivatives(p, xt, u_d, u_q, t_s_nm, inverter_on, k2)
    for i in range(N_STATE):
        xt[i] = x[i] + 0.5 * dt * k2[i]
    derivatives(p, xt, u_d, u_q, t_s_nm, inverter_on, k3)
    for i in range(N_STATE):
        xt[i] = x[i] + dt * k3[i]
    derivatives(p, xt, u_d, u_q, t_s_nm, inverter_on, k4)
    for i in range(N_STATE):
        x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    if not inverter_on:
        x[I_D] = 0.0
        x[I_Q] = 0.0


def new_state() -> np.ndarray:
    return np.zeros(N_STATE)


def new_work() -> np.ndarray:
    return np.zeros((5, N_STATE))
