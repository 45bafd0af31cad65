"""What the DSP does every current-loop period: sample the sensors, estimate speeds, run the PI current loops.

The state of these tasks lives in one float array (indices below) so that a simulation can be
advanced in chunks and stay bit-for-bit deterministic. Sensor noise comes from a private
splitmix64 generator, not numba's global one, for the same reason.
"""

import math

import numpy as np

from profiles.jit import njit

from . import jit_cache  # noqa: F401  (stale cached kernels dropped before numba can load them)

TWO_PI = 2.0 * math.pi

# Indices into the DSP state array.
(
    THETA_M,  # motor encoder, rad (quantised)
    THETA_S,  # flap encoder, rad (quantised)
    I_D,  # sampled currents, A
    I_Q,
    OMEGA_HAT,  # speed estimates, rad/s
    OMEGA_S_HAT,
    THETA_M_PREV,
    THETA_S_PREV,
    INT_D,  # current-PI integrators, V
    INT_Q,
    U_D_APPLIED,  # voltage the inverter applies this period (computed one period ago), V
    U_Q_APPLIED,
    U_D_NEXT,
    U_Q_NEXT,
    VOLT_SAT,  # 1.0 when the last current-loop output was limited
    IQ_REF_ACTIVE,  # i_q* the current loop tracks, A
    IQ_REF_PENDING,
    CUR_SAT,  # 1.0 when i_q* was clamped to i_max
    STARTED,
) = range(19)
N_DSP = 19


def new_state() -> np.ndarray:
    return np.zeros(N_DSP)


def new_rng(seed: float) -> np.ndarray:
    return np.array([np.uint64(int(seed) & 0xFFFFFFFFFFFFFFFF)], dtype=np.uint64)


@njit(cache=True)
def _splitmix64(rng):
    rng[0] += np.uint64(0x9E3779B97F4A7C15)
    z = rng[0]
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def gaussian(rng):
    """A standard normal deviate (Box-Muller) from the private generator."""
    u1 = _splitmix64(rng)
    u2 = _splitmix64(rng)
    return math.sqrt(-2.0 * math.log(1.0 - u1)) * math.cos(TWO_PI * u2)


@njit(cache=True)
def quantise(value, lsb, per_lsb):
    """The nearest multiple of lsb (per_lsb = 1/lsb: a multiplication, not a division, per sample)."""
    return math.floor(value * per_lsb + 0.5) * lsb


@njit(cache=True)
def sensor_scales(p):
    """(lsb, 1/lsb) of the motor encoder, the flap encoder and the current ADC, for :func:`sample_sensors`."""
    lsb_m = TWO_PI / p.enc_motor_counts
    lsb_s = TWO_PI / p.enc_flap_counts
    return lsb_m, 1.0 / lsb_m, lsb_s, 1.0 / lsb_s, p.current_lsb_a, 1.0 / p.current_lsb_a


@njit(cache=True, inline="always")
def sample_sensors(p, scales, x, d, rng):
    """Encoders and current ADC as the DSP reads them at the start of a period; ``scales``: :func:`sensor_scales`."""
    # an encoder counts whole steps from a zero that sits anywhere within a count: floor(x/lsb + phase)
    d[THETA_M] = math.floor(x[0] * scales[1] + p.enc_motor_phase_counts) * scales[0]
    d[THETA_S] = math.floor(x[2] * scales[3] + p.enc_flap_phase_counts) * scales[2]
    i_d = x[4]
    i_q = x[5]
    if p.current_noise_a > 0.0:
        i_d += p.current_noise_a * gaussian(rng)
        i_q += p.current_noise_a * gaussian(rng)
    d[I_D] = quantise(i_d, scales[4], scales[5])
    d[I_Q] = quantise(i_q, scales[4], scales[5])


@njit(cache=True)
def speed_filter_gain(p, period_s):
    """The speed filter's gain per position-loop period (constant for a run: computed once, not per sample)."""
    return 1.0 - math.exp(-TWO_PI * p.speed_filter_hz * period_s)


@njit(cache=True, inline="always")
def estimate_speeds(d, gain, per_period):
    """Encoder-difference speeds through a first-order filter, run at the position-loop rate.

    ``gain``: :func:`speed_filter_gain`; ``per_period``: 1 / the position-loop period.
    """
    if d[STARTED] == 0.0:
        d[THETA_M_PREV] = d[THETA_M]
        d[THETA_S_PREV] = d[THETA_S]
        d[STARTED] = 1.0
    a = gain
    raw_m = (d[THETA_M] - d[THETA_M_PREV]) * per_period
    raw_s = (d[THETA_S] - d[THETA_S_PREV]) * per_period
    d[OMEGA_HAT] += a * (raw_m - d[OMEGA_HAT])
    d[OMEGA_S_HAT] += a * (raw_s - d[OMEGA_S_HAT])
    d[THETA_M_PREV] = d[THETA_M]
    d[THETA_S_PREV] = d[THETA_S]


@njit(cache=True, inline="always")
def set_current_reference(p, d, iq_ref):
    """Clamp i_q* to the current limit; it takes effect one current period later (computation delay)."""
    lim = p.i_max_a
    if iq_ref > lim:
        iq_ref = lim
        d[CUR_SAT] = 1.0
    elif iq_ref < -lim:
        iq_ref = -lim
        d[CUR_SAT] = 1.0
    else:
        d[CUR_SAT] = 0.0
    d[IQ_REF_PENDING] = iq_ref


@njit(cache=True, inline="always")
def current_loop(p, d, period_s):
    """PI on i_d (i_d* = 0) and i_q with dq decoupling and d-axis-priority voltage limit.

    The integrators stop while their axis is limited in the direction of the error (anti-windup).
    The output is applied from the next period on (one-sample computation delay).
    """
    v_max = p.v_dc_v / math.sqrt(3.0)
    we = p.pole_pairs * d[OMEGA_HAT]
    e_d = 0.0 - d[I_D]
    e_q = d[IQ_REF_ACTIVE] - d[I_Q]
    ff_d = -we * p.l_h * d[I_Q]
    ff_q = we * (p.l_h * d[I_D] + p.flux_wb)
    u_d = p.cur_kp_v_per_a * e_d + d[INT_D] + ff_d
    u_q = p.cur_kp_v_per_a * e_q + d[INT_Q] + ff_q
    sat = 0.0
    sat_d = 0.0
    sat_q = 0.0
    if u_d > v_max:
        u_d = v_max
        sat_d = 1.0
    elif u_d < -v_max:
        u_d = -v_max
        sat_d = -1.0
    vq_max = math.sqrt(max(v_max * v_max - u_d * u_d, 0.0))
    if u_q > vq_max:
        u_q = vq_max
        sat_q = 1.0
    elif u_q < -vq_max:
        u_q = -vq_max
        sat_q = -1.0
    if sat_d != 0.0 or sat_q != 0.0:
        sat = 1.0
    if not (sat_d * e_d > 0.0):
        d[INT_D] += p.cur_ki_v_per_as * e_d * period_s
    if not (sat_q * e_q > 0.0):
        d[INT_Q] += p.cur_ki_v_per_as * e_q * period_s
    d[U_D_NEXT] = u_d
    d[U_Q_NEXT] = u_q
    d[VOLT_SAT] = sat


@njit(cache=True, inline="always")
def end_period(d):
    """Latch this period's outputs: the voltage and i_q* computed now act from the next period."""
    d[U_D_APPLIED] = d[U_D_NEXT]
    d[U_Q_APPLIED] = d[U_Q_NEXT]
    d[IQ_REF_ACTIVE] = d[IQ_REF_PENDING]
