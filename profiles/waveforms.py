"""Reference waveforms and load-torque schedules, as the device evaluates them on its own clock.

A profile's reference and load are uploaded as a kind code and a few parameters (never samples);
these compiled functions turn them into values at time t. The reference returns theta_s* and its
first three derivatives (the CNFTSMC needs them, PAPER_NOTES item 9).
"""

import math

import numpy as np
from numba import njit

# Kind codes, shared with the profile model (and later the wire protocol). Order is the code.
REFERENCE_KINDS = ("step", "sinusoid")
LOAD_KINDS = ("none", "constant", "spring", "sinusoid")

# Parameter order per kind (names as in the TOML tables, SI units in the names).
REFERENCE_PARAMS = {
    "step": ("amplitude_rad", "start_s", "offset_rad"),
    "sinusoid": ("amplitude_rad", "frequency_hz", "offset_rad", "phase_rad"),
}
LOAD_PARAMS = {
    "none": (),
    "constant": ("torque_nm",),
    "spring": ("stiffness_nm_per_rad",),
    "sinusoid": ("amplitude_nm", "frequency_hz", "offset_nm"),
}
MAX_PARAMS = 8

TWO_PI = 2.0 * math.pi


@njit(cache=True)
def reference(kind, p, t_s, out):
    """Write theta_s*, its rate, acceleration and jerk at ``t_s`` into ``out[0:4]``."""
    if kind == 0:  # step: derivatives are zero except at the jump itself
        out[0] = p[2] + (p[0] if t_s >= p[1] else 0.0)
        out[1] = 0.0
        out[2] = 0.0
        out[3] = 0.0
    else:  # sinusoid: offset + A sin(2 pi f t + phase)
        w = TWO_PI * p[1]
        ph = w * t_s + p[3]
        s = math.sin(ph)
        c = math.cos(ph)
        out[0] = p[2] + p[0] * s
        out[1] = p[0] * w * c
        out[2] = -p[0] * w * w * s
        out[3] = -p[0] * w * w * w * c


@njit(cache=True)
def load_torque(kind, p, t_s, theta_s_rad):
    """Torque T_s the load simulator applies to the flap, eq. (2) sign: positive opposes positive motion."""
    if kind == 0:
        return 0.0
    if kind == 1:
        return p[0]
    if kind == 2:
        return p[0] * theta_s_rad
    return p[2] + p[0] * math.sin(TWO_PI * p[1] * t_s)


def pack(names: tuple[str, ...], values: dict[str, float]) -> np.ndarray:
    """Kind parameters as the fixed-size array the compiled functions read."""
    arr = np.zeros(MAX_PARAMS)
    for i, name in enumerate(names):
        arr[i] = values[name]
    return arr
