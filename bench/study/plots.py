"""The sweep report's figures: metric distributions per controller, pass rates per limit, sensitivities.

Drawn on ``matplotlib.figure.Figure`` directly (no pyplot, no display), as bench/figures.py does.
"""

from __future__ import annotations

import math

import numpy as np
from matplotlib.figure import Figure

from .report import SweepReport


def all_figures(rep: SweepReport) -> dict[str, Figure]:
    figs = {}
    for prof in dict.fromkeys(g.profile for g in rep.groups):
        figs[f"distributions_{prof}"] = distributions(rep, prof)
    figs["pass_rates"] = pass_rates(rep)
    for g in rep.groups:
        if any(v is not None for row in g.sensitivity.values() for v in row.values()):
            figs[f"sensitivity_{g.profile}_{g.controller}"] = sensitivity(g)
    return figs


def distributions(rep: SweepReport, profile: str) -> Figure:
    """One box plot per metric, one box per controller (whiskers 5-95 %)."""
    groups = [g for g in rep.groups if g.profile == profile]
    values = rep.values  # metric -> (profile, controller) -> array
    metrics = [m for m in rep.metrics if any(np.isfinite(values[m][(profile, g.controller)]).any() for g in groups)]
    ncols = 4
    nrows = max(1, math.ceil(len(metrics) / ncols))
    fig = Figure(figsize=(12, 2.6 * nrows))
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax, m in zip(axes, metrics):
        data = [values[m][(profile, g.controller)] for g in groups]
        data = [d[np.isfinite(d)] for d in data]
        ax.boxplot(data, whis=(5, 95), showfliers=True, flierprops={"markersize": 2})
        ax.set_xticks(range(1, len(groups) + 1), [g.controller for g in groups], fontsize=8)
        ax.set_title(m, fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[len(metrics):]:
        ax.set_visible(False)
    fig.suptitle(f"metric distributions · {profile}")
    fig.tight_layout()
    return fig


def pass_rates(rep: SweepReport) -> Figure:
    labels, rates = [], []
    for g in rep.groups:
        for lim, (r, _) in g.limit_rates.items():
            labels.append(f"{g.profile} · {g.controller} · {lim}")
            rates.append(np.nan if r is None else 100 * r)
    fig = Figure(figsize=(9, 0.3 * len(labels) + 1.2))
    ax = fig.subplots()
    y = np.arange(len(labels))
    ax.barh(y, rates, color=["#080" if r == 100 else "#c60" if r >= 50 else "#c00" for r in np.nan_to_num(rates)])
    ax.set_yticks(y, labels, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 100)
    ax.set_xlabel("points that pass the limit, %")
    ax.grid(alpha=0.3, axis="x")
    fig.suptitle("pass rate per limit")
    fig.tight_layout()
    return fig


def sensitivity(g) -> Figure:
    metrics = [m for m, row in g.sensitivity.items() if any(v is not None for v in row.values())]
    params = list(next(iter(g.sensitivity.values())))
    rho = np.array([[np.nan if g.sensitivity[m][p] is None else g.sensitivity[m][p] for p in params] for m in metrics])
    fig = Figure(figsize=(1.6 * len(params) + 4, 0.35 * len(metrics) + 1.5))
    ax = fig.subplots()
    im = ax.imshow(rho, cmap="RdBu_r", vmin=-1, vmax=1, aspect="auto")
    ax.set_xticks(range(len(params)), params, fontsize=8, rotation=20, ha="right")
    ax.set_yticks(range(len(metrics)), metrics, fontsize=8)
    for (i, j), v in np.ndenumerate(rho):
        if np.isfinite(v):
            ax.text(j, i, f"{v:+.2f}", ha="center", va="center", fontsize=7)
    fig.colorbar(im, ax=ax, label="Spearman ρ")
    fig.suptitle(f"sensitivity · {g.profile} · {g.controller}")
    fig.tight_layout()
    return fig
