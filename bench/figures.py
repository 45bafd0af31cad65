"""The report's figures, each a matplotlib Figure drawn from a run's logged telemetry (and nothing else).

Figures are made with ``matplotlib.figure.Figure`` directly, not through pyplot: nothing global
holds them, and no display is needed. The time series and the phase plane are drawn from what
bench/plotdata.py keeps of a run as its log streams past (a run's ``plots``): a series longer than
:data:`MAX_LINE_POINTS` from its min/max envelope (:func:`envelope` here, built block by block there),
the same pixels in memory bounded whatever the run's length; a long phase plane from the grid cells
its line passes through.
"""

from __future__ import annotations

import numpy as np
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure

from .analysis import Backlash, FrequencyResponse
from .plotdata import MAX_LINE_POINTS, trail_of


def envelope(x: np.ndarray, y: np.ndarray, max_points: int = MAX_LINE_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """``(x, y)`` itself if it has at most ``max_points`` points; else, for each of ``max_points // 2``
    consecutive buckets of samples, its lowest and its highest sample in their order in time. Every
    extreme survives, so a line drawn through them covers the pixels the whole series would."""
    n = y.size
    if n <= max_points:
        return x, y
    per = -(-n // (max_points // 2))  # samples a bucket
    rows = -(-n // per)
    padded = np.empty(rows * per, dtype=y.dtype)
    padded[:n] = y
    padded[n:] = y[-1]  # the last sample repeated: no new extreme
    buckets = padded.reshape(rows, per)
    base = np.arange(rows) * per
    lo, hi = base + buckets.argmin(axis=1), base + buckets.argmax(axis=1)
    idx = np.empty(2 * rows, dtype=np.intp)
    idx[0::2], idx[1::2] = np.minimum(lo, hi), np.maximum(lo, hi)
    idx = np.minimum(idx, n - 1)
    return x[idx], y[idx]


def _series(ax, run, name: str, *args, **kwargs):
    return ax.plot(*run.plots.trace(name), *args, **kwargs)


def _fig(title: str, rows: int = 1):
    fig = Figure(figsize=(9, 3.2 * rows))
    axes = fig.subplots(rows, 1, sharex=True, squeeze=False)
    fig.suptitle(title)
    return fig, [a[0] for a in axes]


def _single(title: str, size: tuple[float, float]):
    fig = Figure(figsize=size)
    ax = fig.subplots()
    fig.suptitle(title)
    return fig, ax


def _finish(ax, ylabel: str) -> None:
    ax.set_xlabel("device time, s")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)


def tracking(runs: list):
    fig, (ax,) = _fig("flap angle and its reference")
    _series(ax, runs[0], "theta_s_ref_rad", "k--", lw=1, label="θs* (reference)")
    for run in runs:
        _series(ax, run, "theta_s_rad", lw=1.2, label=f"θs {run.label}")
    _finish(ax, "rad")
    return fig


def error(runs: list):
    fig, (ax,) = _fig("tracking error θs* − θs")
    for run in runs:
        _series(ax, run, "error_rad", lw=1, label=run.label)
    _finish(ax, "rad")
    return fig


def currents(runs: list):
    fig, (ax_q, ax_d) = _fig("currents", rows=2)
    for run in runs:
        _series(ax_q, run, "i_q_a", lw=1, label=f"i_q {run.label}")
        _series(ax_q, run, "i_q_ref_a", lw=1, ls="--", label=f"i_q* {run.label}")
        _series(ax_d, run, "i_d_a", lw=1, label=f"i_d {run.label}")
    ax_q.set_ylabel("A")
    ax_d.set_ylabel("A")
    ax_d.set_xlabel("device time, s")
    for ax in (ax_q, ax_d):
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    return fig


def _curve(ax, trail, **kwargs) -> None:
    """A curve kept by bench/plotdata.py's Trail: its line, or for a long one the grid cells the line
    passes through, in the colour the line would have."""
    if trail.whole:
        ax.plot(*trail.points(), **kwargs)
        return
    (line,) = ax.plot([], [], **kwargs)  # the legend's entry and the colour cycle's next
    cells = np.ma.masked_where(~trail.grid, trail.grid.astype(float))
    ax.imshow(cells, extent=trail.image_extent, origin="lower", aspect="auto", interpolation="nearest",
              cmap=ListedColormap([line.get_color()]), vmin=0, vmax=1)
    ax.use_sticky_edges = False  # the margins a line gets, not an image's tight limits
    ax.autoscale_view()


def phase_plane(runs: list):
    """Error against error rate, as the paper's Figs. 4-5 (the rate by central differences)."""
    fig, ax = _single("phase plane: e = θs* − θs against ė", (6, 5))
    for run in runs:
        _curve(ax, run.plots.phase, lw=0.8, label=run.label)
    ax.set_xlabel("e, rad")
    ax.set_ylabel("ė, rad/s")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def hysteresis(run, estimate: Backlash):
    """Motor angle referred to the flap, minus the flap angle, against the flap angle: the gap's loop."""
    fig, ax = _single("backlash loop", (7, 5))
    e = run.ema
    _curve(ax, trail_of(e["theta_s_rad"], e["theta_rad"] / run.gear_ratio - e["theta_s_rad"]), lw=0.8)
    for level, name in ((estimate.up_offset_rad, "moving up"), (estimate.down_offset_rad, "moving down")):
        ax.axhline(level / run.gear_ratio, color="grey", ls=":", lw=1)
        ax.text(e["theta_s_rad"].min(), level / run.gear_ratio, f" {name}", va="bottom", fontsize=8)
    fig.suptitle(f"backlash loop: estimated gap {estimate.width_motor_rad * 1e3:.2f} mrad at the motor"
                 f" = {estimate.width_flap_rad * 1e3:.3f} mrad at the flap")
    ax.set_xlabel("θs (flap), rad")
    ax.set_ylabel("θ/η − θs, rad")
    ax.grid(alpha=0.3)
    return fig


def bode(response: FrequencyResponse, label: str):
    fig, (ax_g, ax_p) = _fig(f"frequency response from the chirp · {label}", rows=2)
    ax_g.semilogx(response.frequency_hz, 20 * np.log10(response.gain), "o-", ms=3)
    ax_g.axhline(-3.0, color="grey", ls=":", lw=1)
    bw = response.bandwidth_hz()
    if bw is not None:
        ax_g.axvline(bw, color="r", ls="--", lw=1)
        ax_g.text(bw, -3.0, f" −3 dB at {bw:.2f} Hz", color="r", va="bottom")
    ax_g.set_ylabel("gain, dB")
    ax_p.semilogx(response.frequency_hz, response.phase_deg, "o-", ms=3)
    ax_p.set_ylabel("phase, deg")
    ax_p.set_xlabel("frequency, Hz")
    for ax in (ax_g, ax_p):
        ax.grid(alpha=0.3, which="both")
    return fig

