"""A profile and a parameter set, uploaded to the devices and read back: what a run is configured with."""

from __future__ import annotations

from drivers.catalogue import Controller
from drivers.dsp_params import DspParams
from drivers.ema import EmaClient
from drivers.loadsim import LoadSimClient
from profiles.model import Profile


def upload(ema: EmaClient, load: LoadSimClient | None, profile: Profile, params: DspParams,
           controller: str | None = None) -> dict[str, float]:
    """Write every DSP parameter (with readback), the reference, and the load schedule; returns the readback."""
    controller = controller or profile.controller
    readback = ema.write_parameters(params.dsp_values(), verify=True)
    kind, ref = profile.reference_code()
    ema.upload_reference(kind, list(ref), profile.duration_s, Controller[controller.upper()])
    if load is not None:
        load_kind, load_params = profile.load_code()
        load.upload_schedule(load_kind, list(load_params), profile.duration_s)
    return readback
