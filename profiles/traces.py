"""A profile's reference and load torque over a whole time grid, in numpy: what the bench evaluates.

The envelope check and the live view need the waveforms at thousands of instants before anything
moves; the device evaluates them one instant at a time in its compiled kernel (profiles/waveforms.py).
Evaluating them here with array operations keeps numba out of the bench's process (its set-up is a
quarter of a second: docs/PERFORMANCE.md, "start-up"); tests/test_traces.py holds these equal to the
compiled functions for every kind.
"""

from __future__ import annotations

import math

import numpy as np

from .kinds import MULTISTEP_LEVELS

TWO_PI = 2.0 * math.pi
_LEVELS = np.array(MULTISTEP_LEVELS)


def reference_trace(kind: int, p: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """theta_s* and its rate, acceleration and jerk at every time of ``t_s``: shape (len(t_s), 4)."""
    t = np.asarray(t_s, dtype=float)
    out = np.zeros((t.shape[0], 4))
    if kind == 0:  # step: derivatives are zero except at the jump itself
        out[:, 0] = p[2] + np.where(t >= p[1], p[0], 0.0)
    elif kind == 1:  # sinusoid: offset + A sin(2 pi f t + phase)
        w = TWO_PI * p[1]
        ph = w * t + p[3]
        s, c = np.sin(ph), np.cos(ph)
        out[:, 0] = p[2] + p[0] * s
        out[:, 1] = p[0] * w * c
        out[:, 2] = -p[0] * w * w * s
        out[:, 3] = -p[0] * w * w * w * c
    elif kind == 2:  # multistep: a staircase of steps, each held for dwell_s
        k = np.floor(t / p[1]).astype(np.int64) % len(MULTISTEP_LEVELS)
        out[:, 0] = p[2] + p[0] * _LEVELS[k] / 3.0
    elif kind == 3:  # triangle: +-A, rate 4 A f, starting at the offset going up
        x = (t * p[1] + 0.25) % 1.0  # phase in periods, 0 at the lowest point
        rising = x < 0.5
        out[:, 0] = p[2] + p[0] * np.where(rising, 4.0 * x - 1.0, 3.0 - 4.0 * x)
        out[:, 1] = np.where(rising, 4.0 * p[0] * p[1], -4.0 * p[0] * p[1])
    else:  # chirp: phase 2 pi (f0 t + (f1 - f0) t^2 / (2 T)) up to T, then at f1
        f0, f1, sweep = p[1], p[2], p[3]
        sweeping = t <= sweep
        ph = np.where(sweeping, TWO_PI * (f0 * t + 0.5 * (f1 - f0) * t * t / sweep),
                      TWO_PI * (f0 * sweep + 0.5 * (f1 - f0) * sweep + f1 * (t - sweep)))
        w = np.where(sweeping, TWO_PI * (f0 + (f1 - f0) * t / sweep), TWO_PI * f1)
        a = np.where(sweeping, TWO_PI * (f1 - f0) / sweep, 0.0)
        s, c = np.sin(ph), np.cos(ph)
        out[:, 0] = p[4] + p[0] * s
        out[:, 1] = p[0] * w * c
        out[:, 2] = p[0] * (a * c - w * w * s)
        out[:, 3] = -p[0] * (w * w * w * c + 3.0 * w * a * s)
    return out


def load_trace(kind: int, p: np.ndarray, t_s: np.ndarray, theta_s_rad: np.ndarray,
               omega_s_rad_s: np.ndarray) -> np.ndarray:
    """The torque T_s the load simulator applies at every time of ``t_s``, on the flap's angle and speed there
    (eq. (2) sign: positive opposes positive motion)."""
    t = np.asarray(t_s, dtype=float)
    if kind == 0:
        return np.zeros(t.shape[0])
    if kind == 1:
        return np.full(t.shape[0], float(p[0]))
    if kind == 2:
        return p[0] * np.asarray(theta_s_rad, dtype=float)
    if kind == 4:
        return p[0] * np.asarray(omega_s_rad_s, dtype=float)
    return p[2] + p[0] * np.sin(TWO_PI * p[1] * t)
