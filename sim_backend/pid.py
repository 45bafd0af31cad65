"""The PID baseline a bench engineer would tune: cascaded flap position -> motor speed -> current.

Position loop on the flap encoder: P (+ optional I and D on the rate error) plus velocity
feed-forward, giving a motor-speed demand limited to ``pid_speed_limit_rad_s``. Speed loop: PI on
the motor speed, output i_q*. Both integrators use conditional integration (they hold while their
output is limited in the direction of the error). Gains and their derivation: docs/PAPER.md.
"""

import numpy as np

from profiles.jit import njit

from . import jit_cache  # noqa: F401  (stale cached kernels dropped before numba can load them)

POS_INT, SPEED_INT, OMEGA_REF, SPEED_ERR = range(4)
N_STATE = 4


def new_state() -> np.ndarray:
    return np.zeros(N_STATE)


@njit(cache=True, inline="always")
def update(p, c, theta_s, omega, omega_s, ref, period_s):
    """One position-loop step; returns i_q* in A (before the drive's current limit)."""
    e = ref[0] - theta_s
    e_rate = ref[1] - omega_s
    flap_speed = (
        p.pid_pos_kp_per_s * e + p.pid_pos_ki_per_s2 * c[POS_INT] + p.pid_pos_kd * e_rate + p.pid_vel_ff * ref[1]
    )
    omega_ref = p.gear_ratio * flap_speed
    lim = p.pid_speed_limit_rad_s
    pos_sat = 0.0
    if omega_ref > lim:
        omega_ref = lim
        pos_sat = 1.0
    elif omega_ref < -lim:
        omega_ref = -lim
        pos_sat = -1.0
    if not (pos_sat * e > 0.0):
        c[POS_INT] += e * period_s

    e_w = omega_ref - omega
    iq = p.pid_speed_kp_as_per_rad * e_w + c[SPEED_INT]
    i_lim = p.i_max_a
    i_sat = 0.0
    if iq > i_lim:
        i_sat = 1.0
    elif iq < -i_lim:
        i_sat = -1.0
    if not (i_sat * e_w > 0.0):
        c[SPEED_INT] += p.pid_speed_ki_a_per_rad * e_w * period_s
        c[SPEED_INT] = min(max(c[SPEED_INT], -i_lim), i_lim)
    c[OMEGA_REF] = omega_ref
    c[SPEED_ERR] = e_w
    return iq
