"""BINV: a motor-position controller whose reference is the flap trajectory through a backlash inverse.

Not the paper's controller: the structure issue 11's study found where the CNFTSMC's could not get
(docs/PAPER.md, "The study that matters"). Four parts, each a known remedy for backlash:

1. A reference generator: the flap reference through a third-order error filter (triple pole at
   ``binv_traj_bandwidth_rad_s``) fed forward with the reference's own rate, acceleration and jerk,
   so that a smooth reference passes without lag and a step becomes a monotone trajectory (no
   overshoot by construction), with its speed and acceleration inside the drive's limits.
2. The desired gear torque from that trajectory, T* = (J_s·a + B_s·v + T_s^)/eta, where T_s^ is the
   load torque from an observer on the whole drive (motor and flap together, so the gear's own
   torque, which the backlash makes unmeasurable inside the gap, never enters it), read with its
   innovation's term so that a spring's torque is not 1 + 6·(w/L)² high, and held off within a
   deadband only while the reference holds still (near the flap's resonance against a spring the
   gear passes less torque than either error, and the flank would be chosen on the error).
3. A backlash inverse with hysteresis anchored to T*: the flank the motor should press is the sign
   of T* predicted ``binv_side_lead_s`` ahead, changed only when it passes ``binv_side_threshold_nm``
   the other way; the flank offset side·alpha + T*/k_T reaches the motor through a third-order
   tracking differentiator, so the gap is crossed in a few ms with a bounded motor acceleration,
   around the instant the flap needs no torque.
4. A motor-position PD around theta* = eta·(x + correction) + offset with acceleration and torque
   feed-forward, where the correction is the flap's own error times ``binv_flap_kp`` while the
   reference moves (a flap that needs less torque than the estimate resolves, against a spring
   near its resonance, floats in the gap and the motor's face follows it), none while it holds
   still; there the PD's damping term reads the motor speed low-passed once more.

At rest the motor stays at the flank of the last torque: nothing integrates the flap error, so
nothing drives the motor back and forth across the gap (the PID's and the CNFTSMC's limit cycle).
Runs at the position-loop rate; returns i_q* in A (before the drive's current limit).
"""

import math

import numpy as np

from profiles.jit import njit

(
    GEN_X,  # reference generator: flap angle, rate, acceleration (rad, rad/s, rad/s²)
    GEN_V,
    GEN_A,
    SIDE,  # the flank the motor presses: +1 (motor ahead) or -1
    GAP_X,  # tracking differentiator on the flank offset side·alpha + T*/k_T (motor rad, rad/s, rad/s²)
    GAP_V,
    GAP_A,
    OBS_Y,  # load observer: the momentum angle y (kg·m²·rad), its rate, the disturbance d = -T_s/eta (N·m)
    OBS_YD,
    OBS_D,
    OBS_DD,  # its rate (binv_observer_ramp), N·m/s
    LOAD_HAT,  # the load-torque estimate T_s^ = -eta·d at the flap, N·m
    TORQUE_DEMAND,  # T*, N·m at the motor side
    STARTED,
    OBS_ACC,  # the innovation's term in the observer's acceleration (6·L²·e), low-passed; N·m at the motor side
    REF_SPEED,  # |the reference's rate|, low-passed at binv_traj_bandwidth_rad_s (rad/s): is the reference moving?
    OMEGA_F,  # the motor speed estimate, low-passed again for the position loop's damping (rad/s)
) = range(17)
N_STATE = 17


def new_state() -> np.ndarray:
    return np.zeros(N_STATE)


@njit(cache=True)
def clamp(x, limit):
    return min(max(x, -limit), limit)


@njit(cache=True)
def generator_step(p, c, ref, period_s):
    """Advance the reference generator one sample: e''' + 3w·e'' + 3w²·e' + w³·e = 0 for e = ref - x.

    The jerk is held over the sample and integrated exactly, so that a smooth reference passes with an
    error of order (w·T)² rather than w·T; the rate and acceleration limits hold the trajectory inside
    what the drive can do, for a step of any size. Returns the jerk.
    """
    w = p.binv_traj_bandwidth_rad_s
    x0, v0, a0 = c[GEN_X], c[GEN_V], c[GEN_A]
    jerk = ref[3] + 3.0 * w * (ref[2] - a0) + 3.0 * w * w * (ref[1] - v0) + w * w * w * (ref[0] - x0)
    a_lim = p.binv_traj_accel_limit_rad_s2
    v_lim = p.binv_traj_speed_limit_rad_s
    t = period_s
    a = a0 + t * jerk
    if a > a_lim or a < -a_lim:  # the acceleration limit: the jerk that reaches it
        a = clamp(a, a_lim)
        jerk = (a - a0) / t
    v = v0 + t * a0 + 0.5 * t * t * jerk
    x = x0 + t * v0 + 0.5 * t * t * a0 + t * t * t * jerk / 6.0
    if v > v_lim or v < -v_lim:  # the speed limit: held once reached, with no acceleration winding up past it
        v = clamp(v, v_lim)
        a = 0.0
        x = x0 + 0.5 * t * (v0 + v)
    c[GEN_A] = a
    c[GEN_V] = v
    c[GEN_X] = x
    return jerk


@njit(cache=True)
def load_observer_step(p, c, theta_m, theta_s, omega, omega_s, i_q, period_s):
    """Load observer on the drive's "momentum angle" y = J·theta + (J_s/eta)·theta_s (motor and flap together).

    y'' = K_t·i_q - B·omega - B_s·omega_s/eta + d with d = -T_s/eta: the gear torque is internal to y,
    so the backlash never enters. A triple pole at L on (y, y', d) from the measured angles, not from
    differenced speeds: the flap encoder's count is 0.24 rad/s of differenced speed at 5 kHz, which
    in J_s/eta·omega_s would be 0.2 N·m of noise at L = 60 rad/s.
    """
    eta = p.gear_ratio
    y = p.j_motor_kgm2 * theta_m + p.j_flap_kgm2 / eta * theta_s
    u = 1.5 * p.pole_pairs * p.flux_wb * i_q - p.b_motor_nms_per_rad * omega - p.b_flap_nms_per_rad * omega_s / eta
    if c[STARTED] == 0.0:
        c[OBS_Y] = y
    w = p.binv_observer_bandwidth_rad_s
    e = y - c[OBS_Y]
    if p.binv_observer_ramp != 0.0:
        # d modelled as a ramp (d'' = 0): a quadruple pole at L; a spring load's torque, which follows the flap,
        # is then estimated with an error of order (omega/L)² rather than omega/L
        w2 = w * w
        c[OBS_DD] += period_s * w2 * w2 * e
        c[OBS_D] += period_s * (c[OBS_DD] + 4.0 * w2 * w * e)
        c[OBS_YD] += period_s * (u + c[OBS_D] + 6.0 * w2 * e)
        c[OBS_Y] += period_s * (c[OBS_YD] + 4.0 * w * e)
        # read alone, OBS_D is the load through (4L³s + L⁴)/(s + L)⁴, which is 1 + 6·(w/L)² at a frequency w below
        # L (12 % high at 2 Hz and 90 rad/s: more than a spring at the flap's resonance leaves to the gear); the
        # innovation's term the observer adds to d in y'' makes it (6L²s² + 4L³s + L⁴)/(s + L)⁴, within 4·(w/L)³,
        # and a low-pass keeps the encoders' counts in that term out of the estimate
        wr = p.binv_observer_readout_rad_s
        if wr > 0.0:
            c[OBS_ACC] += period_s * wr * (6.0 * w2 * e - c[OBS_ACC]) / (1.0 + period_s * wr)
    else:
        c[OBS_D] += period_s * w * w * w * e
        c[OBS_YD] += period_s * (u + c[OBS_D] + 3.0 * w * w * e)
        c[OBS_Y] += period_s * (c[OBS_YD] + 3.0 * w * e)
    c[LOAD_HAT] = -eta * (c[OBS_D] + c[OBS_ACC])


@njit(cache=True)
def choose_side(p, c, torque, torque_rate):
    """The hysteresis of the backlash inverse: change flank only when T* predicted ahead passes the threshold."""
    predicted = torque + p.binv_side_lead_s * torque_rate
    th = p.binv_side_threshold_nm
    if c[SIDE] >= 0.0 and predicted < -th:
        c[SIDE] = -1.0
    elif c[SIDE] <= 0.0 and predicted > th:
        c[SIDE] = 1.0


@njit(cache=True)
def gap_step(p, c, target, period_s):
    """Third-order tracking differentiator (triple pole at binv_gap_bandwidth_rad_s) on the flank offset."""
    w = p.binv_gap_bandwidth_rad_s
    c[GAP_A] += period_s * (w * w * w * (target - c[GAP_X]) - 3.0 * w * w * c[GAP_V] - 3.0 * w * c[GAP_A])
    c[GAP_V] += period_s * c[GAP_A]
    c[GAP_X] += period_s * c[GAP_V]


@njit(cache=True)
def damping_speed(p, c, omega, moving, period_s):
    """The motor speed the position loop's damping term reads: the estimate, low-passed once more at rest under load.

    A flap held against a load presses the motor near one of its encoder's counts, and each count the reading
    flips is a speed spike of ~1 rad/s through the damping term (0.05 A). A moving reference keeps the estimate
    as it is (the filter's lag near the gear mode costs tracking), and so does a free flap at rest (the filter
    changes its release from the flank, which moves the limit-cycle failures of the no-load steps).
    """
    if p.binv_speed_filter_hz > 0.0:
        wf = 2.0 * math.pi * p.binv_speed_filter_hz * period_s
        c[OMEGA_F] += wf * (omega - c[OMEGA_F]) / (1.0 + wf)
    else:
        c[OMEGA_F] = omega
    loaded = 1.0  # 0 within the deadband, 1 beyond twice it
    if p.binv_load_deadband_nm > 0.0:
        loaded = min(1.0, max(0.0, abs(c[LOAD_HAT]) / p.binv_load_deadband_nm - 1.0))
    still = (1.0 - moving) * loaded
    return (1.0 - still) * omega + still * c[OMEGA_F]


@njit(cache=True)
def update(p, c, theta_m, theta_s, omega, omega_s, i_q, ref, period_s):
    """One position-loop step; returns i_q* in A. Angles and speeds as the DSP measured them."""
    eta = p.gear_ratio
    k_torque = 1.5 * p.pole_pairs * p.flux_wb
    if c[STARTED] == 0.0:
        c[GEN_X] = theta_s  # the trajectory starts where the flap is, at rest
        c[SIDE] = 1.0
        c[GAP_X] = theta_m - eta * theta_s
    load_observer_step(p, c, theta_m, theta_s, omega, omega_s, i_q, period_s)
    c[STARTED] = 1.0
    x, v, a = c[GEN_X], c[GEN_V], c[GEN_A]  # the trajectory at this sample; the step below is for the next
    jerk = generator_step(p, c, ref, period_s)
    # the observer's estimate within ±binv_load_deadband_nm is not fed forward: at rest with no load its noise
    # would push a flap that nothing holds back (the gap lets it float, and a bounce off a flank is elastic)
    # ... while the reference holds still: a moving reference (a sinusoid's low-passed speed is 0.64 of its peak)
    # fades the deadband out, since against a spring near the flap's resonance the 0.7 N·m it would take off
    # the estimate is more than the whole torque the gear must pass, and the flank would be chosen on it
    c[REF_SPEED] += period_s * p.binv_traj_bandwidth_rad_s * (abs(ref[1]) - c[REF_SPEED])
    moving = 0.0  # 0 while the reference holds still, 1 once it moves (binv_deadband_fade_rad_s = 0: held still)
    if p.binv_deadband_fade_rad_s > 0.0:
        moving = min(1.0, c[REF_SPEED] / p.binv_deadband_fade_rad_s)
    deadband = p.binv_load_deadband_nm * (1.0 - moving)
    load = c[LOAD_HAT] - clamp(c[LOAD_HAT], deadband)
    # the gear torque this trajectory needs (eq. (2) solved for eta·T_L), and its rate without the observer's
    torque = (p.j_flap_kgm2 * a + p.b_flap_nms_per_rad * v + load) / eta
    torque_rate = (p.j_flap_kgm2 * jerk + p.b_flap_nms_per_rad * a) / eta
    c[TORQUE_DEMAND] = torque
    choose_side(p, c, torque, torque_rate)
    gap_step(p, c, c[SIDE] * p.alpha_rad + torque / p.k_t_nm_per_rad, period_s)
    # the flap's own encoder, into the motor reference while the reference moves: where the flap needs less torque
    # than the estimate resolves (a spring cancelling its inertia near 2 Hz), the flank chosen from the torque lets
    # it float across the gap, and this moves the motor's face after it (the float's bound 2·alpha/eta becomes
    # 2·alpha/(eta·(1 + kp))); none at rest, where a free flap is kicked by any motion of the face (docs/PAPER.md)
    correction = moving * p.binv_flap_kp * (x - theta_s)
    theta_ref = eta * (x + correction) + c[GAP_X]
    omega_ref = eta * v + c[GAP_V]
    accel_ref = eta * a + c[GAP_A]
    wm = p.binv_motor_bandwidth_rad_s
    j_contact = p.j_motor_kgm2 + p.j_flap_kgm2 / (eta * eta)  # the feedback is sized for the gear in contact
    omega_d = damping_speed(p, c, omega, moving, period_s)
    feedback = j_contact * (wm * wm * (theta_ref - theta_m) + 2.0 * p.binv_motor_damping * wm * (omega_ref - omega_d))
    motor_torque = p.j_motor_kgm2 * accel_ref + p.b_motor_nms_per_rad * omega_ref + torque + feedback
    return motor_torque / k_torque
