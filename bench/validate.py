"""``bench validate``: a recorded run against its re-simulation, signal by signal, and where the two part.

The model's residual per signal (simulated − measured) is reported as its RMS and as a fraction of the
measured signal's spread; the parting time is the first device time at which the residual's 50 ms
moving RMS exceeds a tenth of that spread (a signal whose noise alone is that large parts at once: its
RMS / spread says so). The metric table is computed on both with the same code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import outfiles, resim
from .metrics import Metrics
from .rundata import RunData
from .judge import metrics_for_signals

PARTING_WINDOW_S = 0.05
PARTING_FRACTION = 0.1


@dataclass(frozen=True)
class SignalFit:
    name: str
    label: str
    unit: str
    rms_residual: float
    spread: float  # standard deviation of the measured signal
    parting_time_s: float | None  # None: the two never part by PARTING_FRACTION of the spread

    @property
    def relative(self) -> float:
        return self.rms_residual / self.spread if self.spread > 0 else math.nan


@dataclass
class Validation:
    run: RunData
    plant: dict[str, float]  # the model's overrides of the DSP's own plant values
    t_s: np.ndarray
    measured: dict[str, np.ndarray]
    simulated: dict[str, np.ndarray]
    fits: list[SignalFit]
    metrics_measured: Metrics
    metrics_simulated: Metrics
    notes: list[str] = field(default_factory=list)

    def residual(self, name: str) -> np.ndarray:
        return self.simulated[name] - self.measured[name]

    def as_json(self) -> dict:
        return {
            "mcap": str(self.run.path), "profile": self.run.profile.name, "controller": self.run.controller,
            "plant": self.plant,
            "signals": {f.name: {"unit": f.unit, "rms_residual": f.rms_residual, "spread": f.spread,
                                 "relative": f.relative, "parting_time_s": f.parting_time_s} for f in self.fits},
            "metrics": {"measured": self.metrics_measured.as_dict(), "simulated": self.metrics_simulated.as_dict()},
            "notes": self.notes,
        }


def parting_time(t_s: np.ndarray, residual: np.ndarray, threshold: float, rate_hz: float) -> float | None:
    """First time the residual's moving RMS over PARTING_WINDOW_S exceeds ``threshold``."""
    n = max(1, int(round(PARTING_WINDOW_S * rate_hz)))
    if residual.size < n:
        return None
    power = np.convolve(residual * residual, np.ones(n) / n, mode="valid")
    above = np.flatnonzero(power > threshold * threshold)
    return None if above.size == 0 else float(t_s[above[0] + n - 1])


def validate(run: RunData, plant: dict[str, float] | None = None) -> Validation:
    plant = dict(plant or {})
    s = resim.setup(run)
    sim = resim.simulate(s, plant)
    t = run.ema["t_s"]
    fits = []
    for name, label, unit in resim.SIGNALS:
        meas = s.measured[name]
        res = sim[name] - meas
        spread = float(np.std(meas))
        fits.append(SignalFit(name, label, unit, float(np.sqrt(np.mean(res * res))), spread,
                              parting_time(t, res, PARTING_FRACTION * spread, run.sample_rate_hz)))
    # the simulated run as the metrics read it: the model's angles, current and voltages; the logged
    # channels the model does not produce (the reference, the flags) as they were
    sim_signals = {**run.ema, **{k: v for k, v in sim.items() if k in run.ema}}
    rig = s.dsp.with_overrides(plant)
    m_meas = metrics_for_signals(run.profile, run.ema, run.gear_ratio, run.alpha_rad, run.sample_rate_hz)
    m_sim = metrics_for_signals(run.profile, sim_signals, rig.gear_ratio, rig.alpha_rad, run.sample_rate_hz)
    notes = []
    if s.assumed:
        notes.append(f"the log holds no readback of {', '.join(s.assumed)} (an older protocol): their defaults were used")
    return Validation(run, plant, t, s.measured, sim, fits, m_meas, m_sim, notes)


# --- figures and the page

def figures(v: Validation) -> dict[str, object]:
    from matplotlib.figure import Figure

    overlay = Figure(figsize=(10, 2.4 * len(v.fits)), layout="constrained")
    axes = overlay.subplots(len(v.fits), 1, sharex=True, squeeze=False)
    overlay.suptitle(f"measured and re-simulated · {v.run.label}")
    for ax, f in zip(axes[:, 0], v.fits):
        ax.plot(v.t_s, v.measured[f.name], lw=1, label=f"{f.label} measured, {f.unit}")
        ax.plot(v.t_s, v.simulated[f.name], lw=1, ls="--", label=f"{f.label} simulated, {f.unit}")
        ax.set_ylabel(f.unit)
        ax.legend(fontsize=8, loc="upper right")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("device time, s")
    residuals = Figure(figsize=(10, 4), layout="constrained")
    ax = residuals.subplots()
    residuals.suptitle("where the model and the run part: residual / measured spread (50 ms moving RMS)")
    n = max(1, int(round(PARTING_WINDOW_S * v.run.sample_rate_hz)))
    for f in v.fits:
        r = v.residual(f.name) / (f.spread if f.spread > 0 else 1.0)
        moving = np.sqrt(np.convolve(r * r, np.ones(n) / n, mode="same"))
        ax.plot(v.t_s, moving, lw=1, label=f"{f.label} (RMS {f.relative:.3g})")
    ax.axhline(PARTING_FRACTION, color="grey", ls=":", lw=1)
    ax.set_xlabel("device time, s")
    ax.set_ylabel("residual / spread")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return {"overlay": overlay, "residuals": residuals}


def write_validation(v: Validation, out_dir) -> tuple[list, object]:
    import base64
    import html
    from pathlib import Path

    from .report import STYLE, _fmt, _table, write_pngs

    out_dir = Path(out_dir)
    stem = f"{v.run.path.stem}_validate"
    pngs, images = write_pngs(figures(v), out_dir, stem)
    signal_rows = [[html.escape(f.label), f.unit, _fmt(f.rms_residual), _fmt(f.spread), _fmt(f.relative),
                    "never" if f.parting_time_s is None else f"{f.parting_time_s:.3f} s"] for f in v.fits]
    meas, sim = v.metrics_measured.as_dict(), v.metrics_simulated.as_dict()
    metric_rows = [[name, _fmt(meas[name]), _fmt(sim[name]),
                    _fmt(None if meas[name] is None or sim[name] is None else sim[name] - meas[name])]
                   for name in meas if meas[name] is not None or sim[name] is not None]
    plant = ", ".join(f"{k} = {val}" if isinstance(val, str) else f"{k} = {val:g}"  # an option's value is a name
                      for k, val in v.plant.items()) or "the DSP's own values (as read back)"
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>validate {html.escape(v.run.label)}</title>"
             f"<style>{STYLE}</style></head><body>",
             f"<h1>Model against run: {html.escape(v.run.label)}</h1>",
             f"<p>log: <code>{html.escape(str(v.run.path))}</code><br>plant model: {html.escape(plant)}</p>",
             "<h2>Residuals (simulated − measured)</h2>",
             _table(["signal", "unit", "RMS residual", "measured spread (σ)", "RMS / σ", "parting time"], signal_rows),
             "<h2>Metrics, measured and simulated</h2>",
             _table(["metric", "measured", "simulated", "simulated − measured"], metric_rows)]
    parts += [f"<p><i>{html.escape(n)}</i></p>" for n in v.notes]
    for name, data in images:
        parts.append(f"<h2>{name}</h2><img alt='{name}' src='data:image/png;base64,{base64.b64encode(data).decode()}'>")
    parts.append("</body></html>")
    page = out_dir / f"{stem}.html"
    outfiles.write_text(page, "\n".join(parts), "--out")
    return pngs, page
