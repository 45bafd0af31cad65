"""What a run's log says beyond its metrics, for reports and the history: backlash width, bandwidth.

The backlash width from a triangle's slow reversals under a damper, the −3 dB bandwidth from a chirp
(bench/analysis.py does the measuring); a profile of another kind, or a run they cannot read, has none.
"""

from __future__ import annotations

import numpy as np

from .analysis import Backlash, ChirpResponse, FrequencyResponse, backlash_width
from .rundata import RunData


def backlash(run: RunData) -> Backlash | None:
    if run.profile.reference.kind != "triangle":
        return None
    e = run.ema
    rate = np.gradient(e["theta_s_ref_rad"], e["t_s"])
    torque = None
    if run.load and run.load["sample_counter"].size == e["sample_counter"].size:
        torque = run.load["torque_meas_nm"]
    try:
        return backlash_width(e["t_s"], e["theta_rad"], e["theta_s_rad"], run.gear_ratio, rate,
                              load_torque_nm=torque, mesh_stiffness_nm_per_rad=run.parameters.get("k_t_nm_per_rad"))
    except ValueError:
        return None


def chirp_of(profile) -> ChirpResponse:
    """The frequency response a chirp profile's run is measured for, to be fed its telemetry."""
    p = profile.reference.params
    return ChirpResponse(p["f0_hz"], p["f1_hz"], min(p["sweep_s"], profile.duration_s))


def frequency_response(run: RunData) -> FrequencyResponse | None:
    if run.profile.reference.kind != "chirp":
        return None
    if getattr(run, "response", None) is not None:  # a streamed run's (bench/runsummary.py), measured as it passed
        return run.response
    e = run.ema
    response = chirp_of(run.profile)
    response.add(e["t_s"], e["theta_s_rad"], e["theta_s_ref_rad"])
    return response.result(float(e["t_s"][0]), float(e["t_s"][-1]))


def derived_metrics(run: RunData) -> dict[str, float]:
    """Name -> value of what applies to this run's profile (backlash_width_motor_rad, bandwidth_hz)."""
    out: dict[str, float] = {}
    b = backlash(run)
    if b is not None:
        out["backlash_width_motor_rad"] = b.width_motor_rad
        out["backlash_width_flap_rad"] = b.width_flap_rad
    response = frequency_response(run)
    if response is not None and response.bandwidth_hz() is not None:
        out["bandwidth_hz"] = float(response.bandwidth_hz())
    return out
