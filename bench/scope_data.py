"""A scope capture on the host: the uploaded int16 samples with their scales and timing, and what is
measured from them (the high-frequency metrics the 1 kHz telemetry cannot see).

The same :class:`Capture` comes from a run's upload (bench/scope.py) and from its log (``/ema/scope``,
``scope`` metadata), so a live run and ``bench report`` compute the same numbers.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from drivers import scope

from . import schemas
from .metrics import Metrics, hf_rms, sees_band

TOPIC = "/ema/scope"
METADATA = "scope"


@dataclass(frozen=True)
class Capture:
    channels: tuple[str, ...]
    scales: tuple[float, ...]  # int16 LSB of each channel, SI
    raw: np.ndarray  # int16, (samples, channels)
    sample_rate_hz: float
    t0_s: float  # device time of sample 0 (since START)
    trigger: str  # start, time, rising, falling, fault
    trigger_index: int  # the capture sample at which the trigger fired
    decimation: int
    attempts: int = 1  # block requests it took (more than the blocks: retried after a lost frame)

    @property
    def samples(self) -> int:
        return int(self.raw.shape[0])

    @property
    def t_s(self) -> np.ndarray:
        return self.t0_s + np.arange(self.samples) / self.sample_rate_hz

    def values(self, channel: str) -> np.ndarray:
        """A channel in its SI unit."""
        i = self.channels.index(channel)
        return self.raw[:, i].astype(float) * self.scales[i]

    def signals(self) -> dict[str, np.ndarray]:
        return {name: self.values(name) for name in self.channels}

    def describe(self, controller: str = "") -> dict[str, str]:
        """The ``scope`` metadata of the run's log: what reading ``/ema/scope`` back needs (the channels
        as the DBC's ScopeChannels names them; their units, the controller's terms' from frame D)."""
        return {"channels": ",".join(self.channels), "scales": ",".join(repr(s) for s in self.scales),
                "units": ",".join(channel_label(c, controller)[1] for c in self.channels), "samples": str(self.samples),
                "sample_rate_hz": repr(self.sample_rate_hz), "t0_s": repr(self.t0_s), "trigger": self.trigger,
                "trigger_index": str(self.trigger_index), "trigger_t_s": repr(self.trigger_t_s),
                "decimation": str(self.decimation), "attempts": str(self.attempts)}

    @property
    def trigger_t_s(self) -> float:
        return self.t0_s + self.trigger_index / self.sample_rate_hz


def channel_label(name: str, controller: str | None) -> tuple[str, str]:
    """A channel's name and unit as the user sees them: the controller's terms as frame D names them
    and with its units (ctrl_a: ``s1_rad``, rad, while the CNFTSMC runs)."""
    if name in schemas.TERMS:
        return schemas.logged_name(name, controller), schemas.term_units(controller)[schemas.TERMS.index(name)]
    return name, scope.UNITS[name]


def from_log(meta: dict[str, str], columns: dict[str, np.ndarray]) -> Capture | None:
    """The capture of a run's log (``scope`` metadata and the ``/ema/scope`` columns), or None if it has none."""
    if not meta or not columns or "samples" not in meta:
        return None
    channels = tuple(meta["channels"].split(","))  # the DBC's ScopeChannels names (ctrl_a, ...)
    columns = schemas.sample_names(columns)  # the log's fields name the controller's terms (s1_rad, ...)
    scales = tuple(float(s) for s in meta["scales"].split(","))
    raw = np.column_stack([np.rint(columns[c] / s) for c, s in zip(channels, scales)]).astype(np.int16)
    return Capture(channels, scales, raw, float(meta["sample_rate_hz"]), float(meta["t0_s"]), meta["trigger"],
                   int(meta["trigger_index"]), int(meta["decimation"]), int(meta.get("attempts", "1")))


def hf_rms_by_channel(capture: Capture) -> dict[str, float | None]:
    """RMS above HF_CUTOFF_HZ of each channel (bench.metrics.hf_rms), None where the rate cannot see the band."""
    if not sees_band(capture.sample_rate_hz):
        return {c: None for c in capture.channels}
    return {c: hf_rms(capture.values(c), capture.sample_rate_hz) for c in capture.channels}


def with_hf(metrics: Metrics | None, capture: Capture | None) -> Metrics | None:
    """``hf_current_rms_a`` from the capture's i_q (over the capture's window), where the telemetry has none."""
    if metrics is None or capture is None or "i_q_a" not in capture.channels:
        return metrics
    value = hf_rms_by_channel(capture)["i_q_a"]
    if value is None or not math.isfinite(value):
        return metrics
    return dataclasses.replace(metrics, hf_current_rms_a=value)
