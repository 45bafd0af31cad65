"""Reference waveforms and load-torque schedules, as the device evaluates them on its own clock.

A profile's reference and load are uploaded as a kind code and a few parameters (never samples);
these compiled functions turn them into values at time t, one instant per call, inside the
simulation's kernel. The reference returns theta_s* and its first three derivatives (the CNFTSMC
needs them, PAPER_NOTES item 9). The bench evaluates the same waveforms over whole time grids
without numba (profiles/traces.py; tests/test_traces.py holds the two equal).
"""

import math

import numpy as np

from .jit import njit
from .kinds import (  # noqa: F401  (re-exported: the simulation's kernels read them here)
    LOAD_DAMPER,
    LOAD_KINDS,
    LOAD_PARAMS,
    LOAD_SPRING,
    MAX_PARAMS,
    MULTISTEP_LEVELS,
    REFERENCE_KINDS,
    REFERENCE_PARAMS,
    pack,
)

TWO_PI = 2.0 * math.pi
_LEVELS = np.array(MULTISTEP_LEVELS)


@njit(cache=True)
def reference(kind, p, t_s, out):
    """Write theta_s*, its rate, acceleration and jerk at ``t_s`` into ``out[0:4]``."""
    if kind == 0:  # step: derivatives are zero except at the jump itself
        out[0] = p[2] + (p[0] if t_s >= p[1] else 0.0)
        out[1] = 0.0
        out[2] = 0.0
        out[3] = 0.0
    elif kind == 1:  # sinusoid: offset + A sin(2 pi f t + phase)
        w = TWO_PI * p[1]
        ph = w * t_s + p[3]
        s = math.sin(ph)
        c = math.cos(ph)
        out[0] = p[2] + p[0] * s
        out[1] = p[0] * w * c
        out[2] = -p[0] * w * w * s
        out[3] = -p[0] * w * w * w * c
    elif kind == 2:  # multistep: a staircase of steps, each held for dwell_s
        k = int(math.floor(t_s / p[1])) % 12
        out[0] = p[2] + p[0] * _LEVELS[k] / 3.0
        out[1] = 0.0
        out[2] = 0.0
        out[3] = 0.0
    elif kind == 3:  # triangle: +-A, rate 4 A f, starting at the offset going up
        x = (t_s * p[1] + 0.25) % 1.0  # phase in periods, 0 at the lowest point
        if x < 0.5:
            out[0] = p[2] + p[0] * (4.0 * x - 1.0)
            out[1] = 4.0 * p[0] * p[1]
        else:
            out[0] = p[2] + p[0] * (3.0 - 4.0 * x)
            out[1] = -4.0 * p[0] * p[1]
        out[2] = 0.0
        out[3] = 0.0
    else:  # chirp: phase 2 pi (f0 t + (f1 - f0) t^2 / (2 T)) up to T, then at f1
        f0, f1, sweep = p[1], p[2], p[3]
        if t_s <= sweep:
            ph = TWO_PI * (f0 * t_s + 0.5 * (f1 - f0) * t_s * t_s / sweep)
            w = TWO_PI * (f0 + (f1 - f0) * t_s / sweep)
            a = TWO_PI * (f1 - f0) / sweep
        else:
            ph = TWO_PI * (f0 * sweep + 0.5 * (f1 - f0) * sweep + f1 * (t_s - sweep))
            w = TWO_PI * f1
            a = 0.0
        s = math.sin(ph)
        c = math.cos(ph)
        out[0] = p[4] + p[0] * s
        out[1] = p[0] * w * c
        out[2] = p[0] * (a * c - w * w * s)
        out[3] = -p[0] * (w * w * w * c + 3.0 * w * a * s)


@njit(cache=True)
def load_torque(kind, p, t_s, theta_s_rad, omega_s_rad_s):
    """Torque T_s the load simulator applies to the flap, eq. (2) sign: positive opposes positive motion."""
    if kind == 0:
        return 0.0
    if kind == 1:
        return p[0]
    if kind == 2:
        return p[0] * theta_s_rad
    if kind == 4:
        return p[0] * omega_s_rad_s
    return p[2] + p[0] * math.sin(TWO_PI * p[1] * t_s)
