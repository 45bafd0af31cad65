"""The report's scope section: the capture's time traces and spectra, and the RMS of each channel above 500 Hz.

What the 1 kHz telemetry cannot show (the paper's "chattering-free" claim is about i_q and the voltages
above 500 Hz) comes from the DSP's capture at the current-loop rate (bench/scope_data.py).
"""

from __future__ import annotations

import html

import numpy as np
from matplotlib.figure import Figure

from .metrics import HF_CUTOFF_HZ
from .scope_data import Capture, channel_label, hf_rms_by_channel


def amplitude_spectrum(x: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """One-sided amplitude spectrum (mean removed, Hann window, amplitude-corrected): frequencies and amplitudes."""
    n = x.size
    window = np.hanning(n)
    spec = np.fft.rfft((x - x.mean()) * window)
    amp = 2.0 * np.abs(spec) / window.sum()
    amp[0] /= 2.0
    return np.fft.rfftfreq(n, 1.0 / rate_hz), amp


def figure(capture: Capture, controller: str = "") -> Figure:
    """Each channel: its trace over the capture (the trigger marked) beside its spectrum (the 500 Hz cut-off marked)."""
    n = len(capture.channels)
    fig = Figure(figsize=(11, 2.6 * n))
    axes = fig.subplots(n, 2, squeeze=False, gridspec_kw={"width_ratios": [3, 2]})
    fig.suptitle(f"scope: {capture.samples} samples at {capture.sample_rate_hz:g} Hz, trigger {capture.trigger}")
    t = capture.t_s
    for row, name in enumerate(capture.channels):
        trace, spectrum = axes[row]
        label, unit = channel_label(name, controller)  # ctrl_a as frame D names it: s1_rad, rad
        x = capture.values(name)
        trace.plot(t, x, lw=0.7)
        trace.axvline(capture.trigger_t_s, color="r", lw=0.8, ls="--", label="trigger")
        trace.set_ylabel(f"{label}{f', {unit}' if unit else ''}")
        trace.grid(alpha=0.3)
        if x.size >= 4:
            f, amp = amplitude_spectrum(x, capture.sample_rate_hz)
            spectrum.semilogy(f[1:], np.maximum(amp[1:], 1e-12), lw=0.7)
        spectrum.axvline(HF_CUTOFF_HZ, color="r", lw=0.8, ls="--", label=f"{HF_CUTOFF_HZ:g} Hz")
        spectrum.set_ylabel(f"amplitude{f', {unit}' if unit else ''}")
        spectrum.grid(alpha=0.3, which="both")
        if row == 0:
            trace.legend(fontsize=8)
            spectrum.legend(fontsize=8)
    axes[-1][0].set_xlabel("device time, s")
    axes[-1][1].set_xlabel("frequency, Hz")
    return fig


def section(capture: Capture, controller: str = "") -> str:
    """The HTML of the report's scope section (the figure itself goes with the report's other figures)."""
    hf = hf_rms_by_channel(capture)
    rows = "".join(
        f"<tr><td>{html.escape(label)}</td><td>{html.escape(unit)}</td><td>{lsb:.3g}</td>"
        f"<td>{'n/a' if hf[name] is None else f'{hf[name]:.4g}'}</td></tr>"
        for name, lsb in zip(capture.channels, capture.scales) for label, unit in [channel_label(name, controller)])
    return (f"<h2>Scope (the DSP's capture at {capture.sample_rate_hz:g} Hz)</h2>"
            f"<p>{capture.samples} samples from t = {capture.t0_s:.4f} s, trigger <b>{html.escape(capture.trigger)}</b>"
            f" at t = {capture.trigger_t_s:.4f} s (sample {capture.trigger_index}), every {capture.decimation}"
            f" current-loop period(s); uploaded in {capture.attempts} block request(s)."
            + (" hf_current_rms_a above is computed from this capture, over its window." if "i_q_a" in capture.channels
               else "") + "</p>"
            f"<table><tr><th>channel</th><th>unit</th><th>LSB</th><th>RMS above {HF_CUTOFF_HZ:g} Hz</th></tr>"
            f"{rows}</table>")


def summary(capture: Capture, controller: str = "") -> dict:
    """For ``bench report --json``: the channels under the names the user sees (s1_rad for ctrl_a, ...)."""
    names = [channel_label(c, controller)[0] for c in capture.channels]
    hf = hf_rms_by_channel(capture)
    return {"channels": names, "samples": capture.samples, "sample_rate_hz": capture.sample_rate_hz,
            "trigger": capture.trigger, "trigger_t_s": capture.trigger_t_s,
            "hf_rms": {name: hf[c] for name, c in zip(names, capture.channels)}}
