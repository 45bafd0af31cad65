"""The EMA plant: PMSM in dq axes (eq. 1), flap (eq. 2), true dead-zone backlash (eq. 3), averaged inverter.

State vector x = [theta, omega, theta_s, omega_s, i_d, i_q] (motor rad, rad/s; flap rad, rad/s; A).
Integrated with classical RK4, the voltage and the load torque held over a step (the inverter is
averaged over a PWM period, the load simulator is far slower than the step). The engine advances a
period at a time (:func:`advance_period`): long steps while the gear stays on one branch of the dead
zone, short ones split at the contact instant in a period where it changes branch.
"""

import math

import numpy as np

from profiles.jit import njit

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


@njit(cache=True)
def reciprocals(p):
    """1/L, 1/J, 1/J_s and 1/(friction smoothing speed): the step multiplies, as a division costs several times more."""
    return 1.0 / p.l_h, 1.0 / p.j_motor_kgm2, 1.0 / p.j_flap_kgm2, 1.0 / p.friction_smoothing_rad_s


@njit(cache=True, inline="always")
def _rhs(p, q, th, w, ths, ws, i_d, i_q, u_d, u_q, t_load_nm, inverter_on):
    """dx/dt of eqs. (1)-(2) on scalars (kept in registers by the compiler); ``q``: :func:`reciprocals`."""
    t_l = _gear_torque(p, th, w, ths, ws)
    we = p.pole_pairs * w
    t_m = 1.5 * p.pole_pairs * p.flux_wb * i_q - p.b_motor_nms_per_rad * w - t_l
    if p.friction_coulomb_nm != 0.0:  # not in the paper: Coulomb friction of motor and gear, smoothed at rest
        t_m -= p.friction_coulomb_nm * math.tanh(w * q[3])
    dw = t_m * q[1]
    dws = (p.gear_ratio * t_l - p.b_flap_nms_per_rad * ws - t_load_nm) * q[2]
    if inverter_on:
        did = (u_d - p.r_ohm * i_d + we * p.l_h * i_q) * q[0]
        diq = (u_q - p.r_ohm * i_q - we * p.l_h * i_d - we * p.flux_wb) * q[0]
    else:
        did = 0.0
        diq = 0.0
    return w, dw, ws, dws, did, diq


@njit(cache=True)
def limit_voltage(u_d, u_q, v_max):
    """Averaged inverter: the dq voltage vector is limited to the circle |u| <= v_max (scaled)."""
    mag2 = u_d * u_d + u_q * u_q
    if mag2 > v_max * v_max:  # the square root only when it limits (the current loop rarely asks for more)
        k = v_max / math.sqrt(mag2)
        return u_d * k, u_q * k
    return u_d, u_q


@njit(cache=True, inline="always")
def _branch(p, th, ths):
    """Which branch of eq. (3) the gear is on: -1 or +1 in contact, 0 in the gap (as dead_zone_torque decides)."""
    delta = th - p.gear_ratio * ths
    if delta > p.alpha_rad:
        return 1
    if delta < -p.alpha_rad:
        return -1
    return 0


@njit(cache=True, inline="always")
def _rk4(p, q, a0, a1, a2, a3, a4, a5, u_d, u_q, t_load_nm, inverter_on, dt):
    """One classical RK4 step on scalars: the new state, and whether every stage saw the start's gear branch."""
    h2 = 0.5 * dt
    k1 = _rhs(p, q, a0, a1, a2, a3, a4, a5, u_d, u_q, t_load_nm, inverter_on)
    b2 = (a0 + h2 * k1[0], a1 + h2 * k1[1], a2 + h2 * k1[2], a3 + h2 * k1[3], a4 + h2 * k1[4], a5 + h2 * k1[5])
    k2 = _rhs(p, q, b2[0], b2[1], b2[2], b2[3], b2[4], b2[5], u_d, u_q, t_load_nm, inverter_on)
    b3 = (a0 + h2 * k2[0], a1 + h2 * k2[1], a2 + h2 * k2[2], a3 + h2 * k2[3], a4 + h2 * k2[4], a5 + h2 * k2[5])
    k3 = _rhs(p, q, b3[0], b3[1], b3[2], b3[3], b3[4], b3[5], u_d, u_q, t_load_nm, inverter_on)
    b4 = (a0 + dt * k3[0], a1 + dt * k3[1], a2 + dt * k3[2], a3 + dt * k3[3], a4 + dt * k3[4], a5 + dt * k3[5])
    k4 = _rhs(p, q, b4[0], b4[1], b4[2], b4[3], b4[4], b4[5], u_d, u_q, t_load_nm, inverter_on)
    s = dt / 6.0
    n0 = a0 + s * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
    n1 = a1 + s * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
    n2 = a2 + s * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
    n3 = a3 + s * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
    n4 = a4 + s * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4])
    n5 = a5 + s * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5])
    # the same branch at every stage: the gap's extremes over the stages against the dead zone's edges,
    # without a branch per stage (a mispredicted one costs more than the step's arithmetic)
    eta = p.gear_ratio
    g1, g2, g3, g4 = b2[0] - eta * b2[2], b3[0] - eta * b3[2], b4[0] - eta * b4[2], n0 - eta * n2
    lo = min(min(g1, g2), min(g3, g4))
    hi = max(max(g1, g2), max(g3, g4))
    b = _branch(p, a0, a2)
    if b > 0:
        smooth = lo > p.alpha_rad
    elif b < 0:
        smooth = hi < -p.alpha_rad
    else:
        smooth = hi <= p.alpha_rad and lo >= -p.alpha_rad
    return n0, n1, n2, n3, n4, n5, smooth


@njit(cache=True)
def rk4_step(p, x, u_d, u_q, t_load_nm, inverter_on, dt):
    """Advance x in place by one classical RK4 step of dt (inputs held over the step)."""
    q = reciprocals(p)
    n0, n1, n2, n3, n4, n5, _ = _rk4(p, q, x[0], x[1], x[2], x[3], x[4], x[5], u_d, u_q, t_load_nm, inverter_on, dt)
    x[0], x[1], x[2], x[3], x[4], x[5] = n0, n1, n2, n3, n4, n5
    if not inverter_on:
        x[I_D] = 0.0
        x[I_Q] = 0.0


@njit(cache=True, inline="always")
def advance_period(p, q, x, u_d, u_q, t_load_nm, period_s, n_smooth, n_impact):
    """Advance x over one period with its inputs held: in ``n_smooth`` RK4 steps while the gear stays on one
    branch of eq. (3), else (the period holds a contact change) in ``n_impact``; returns the steps kept.

    Between contact changes the plant is smooth (linear but for the back-EMF product and the optional
    friction), where RK4's error falls as h⁴; across the dead zone's kink it falls only as h², so the
    short step is spent only on the periods that hold a kink. A trial on the long step that meets a
    kink at any stage is thrown away and the period is integrated again from its start.
    """
    if n_smooth < n_impact:
        a0, a1, a2, a3, a4, a5 = x[0], x[1], x[2], x[3], x[4], x[5]
        h = period_s / n_smooth
        smooth = True
        for _ in range(n_smooth):
            a0, a1, a2, a3, a4, a5, smooth = _rk4(p, q, a0, a1, a2, a3, a4, a5, u_d, u_q, t_load_nm, True, h)
            if not smooth:
                break
        if smooth:
            x[0], x[1], x[2], x[3], x[4], x[5] = a0, a1, a2, a3, a4, a5
            return n_smooth
    h = period_s / n_impact
    for _ in range(n_impact):
        step_through_contact(p, q, x, u_d, u_q, t_load_nm, h)
    return n_impact


@njit(cache=True)
def step_through_contact(p, q, x, u_d, u_q, t_load_nm, dt):
    """One RK4 step of dt, split where the gear changes branch, so that neither part straddles the kink.

    The contact instant is where delta = ±alpha; it is found by regula falsi (Illinois) on delta at
    the end of RK4 steps from the start, whose delta is nearly linear over a step (a few iterations
    place it within nanoseconds). A step that only grazes the other branch at a stage is kept whole.
    """
    a0, a1, a2, a3, a4, a5 = x[0], x[1], x[2], x[3], x[4], x[5]
    n0, n1, n2, n3, n4, n5, smooth = _rk4(p, q, a0, a1, a2, a3, a4, a5, u_d, u_q, t_load_nm, True, dt)
    b_start = _branch(p, a0, a2)
    b_end = _branch(p, n0, n2)
    if not smooth and b_end != b_start and b_end + b_start != 0:
        edge = p.alpha_rad if b_end + b_start > 0 else -p.alpha_rad
        t_lo, g_lo = 0.0, a0 - p.gear_ratio * a2 - edge
        t_hi, g_hi = dt, n0 - p.gear_ratio * n2 - edge
        side = 0
        tau = dt
        c0, c1, c2, c3, c4, c5 = n0, n1, n2, n3, n4, n5
        for _ in range(CONTACT_ITERATIONS):
            tau = t_lo - g_lo * (t_hi - t_lo) / (g_hi - g_lo)
            c0, c1, c2, c3, c4, c5, _ = _rk4(p, q, a0, a1, a2, a3, a4, a5, u_d, u_q, t_load_nm, True, tau)
            g = c0 - p.gear_ratio * c2 - edge
            if g == 0.0:
                break
            if (g > 0.0) == (g_hi > 0.0):
                t_hi, g_hi = tau, g
                if side == 1:
                    g_lo *= 0.5  # Illinois: keeps the stale end from slowing the iteration to a crawl
                side = 1
            else:
                t_lo, g_lo = tau, g
                if side == -1:
                    g_hi *= 0.5
                side = -1
        n0, n1, n2, n3, n4, n5, _ = _rk4(p, q, c0, c1, c2, c3, c4, c5, u_d, u_q, t_load_nm, True, dt - tau)
    x[0], x[1], x[2], x[3], x[4], x[5] = n0, n1, n2, n3, n4, n5


CONTACT_ITERATIONS = 4


SMOOTH_STEP = 0.2  # |λ·h| the long step may reach on the plant's fastest smooth mode
LONG_STEP_SUBSTEPS = 2.5  # the long step spans this many substeps (50 µs at the default 20 µs)


def steps_per_period(params) -> tuple[int, int]:
    """(n_smooth, n_impact) for :func:`advance_period`: ``substeps`` in a period with a contact change, and
    ``substeps / LONG_STEP_SUBSTEPS`` (at least one) elsewhere, or more if the plant's fastest smooth mode
    needs them for |λ·h| <= SMOOTH_STEP.

    ``substeps`` scales both steps, so halving the step halves both. The long step's length: at 50 µs a
    closed loop's trajectory stays within 1e-9 rad of a 2.5 µs integration over 0.5 s; at 100 µs (about
    1e-8 rad) the difference is enough to move an encoder reading by a count now and then, after which the
    two runs part by a count's worth (docs/PERFORMANCE.md). The bound on |λ·h| keeps the long step
    accurate for any parameters: the gear mesh in contact, the winding (R/L, and the electrical rotation
    at the highest speed the DC link allows) and the smoothed Coulomb friction at rest.
    """
    n_impact = int(params.substeps)
    mechanical, electrical = params.plant_rates_per_s()
    rotation = params.v_max_v / params.flux_wb  # p·omega at the speed where the back-EMF meets V_dc/sqrt(3)
    winding = math.hypot(electrical, rotation)
    friction = params.friction_coulomb_nm / (params.friction_smoothing_rad_s * params.j_motor_kgm2)
    period_s = 1.0 / params.current_loop_hz
    fastest = max(mechanical + friction, winding)
    n_smooth = max(math.ceil(n_impact / LONG_STEP_SUBSTEPS), math.ceil(fastest * period_s / SMOOTH_STEP))
    return min(n_smooth, n_impact), n_impact


def new_state() -> np.ndarray:
    return np.zeros(N_STATE)

