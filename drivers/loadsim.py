"""``LoadSimClient``: the load simulator from the host: its torque schedule, and its telemetry as :class:`LoadSample`."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from . import catalogue
from .catalogue import DeviceType
from .device import DeviceClient, profile_fields
from .link import Link
from .telemetry import LoadSample, SampleAssembler
from .transport import Frame, Transport


def load_sample(counter: int, parts: list, host_time_ns: int, telemetry_hz: float) -> LoadSample:
    """A load-simulator sample from its one decoded frame."""
    v = parts[0]
    return LoadSample(counter, counter / telemetry_hz, v[1], v[2], v[3], host_time_ns)


class LoadSimClient(DeviceClient):
    NODE = catalogue.NODE_LOAD_SIM
    DEVICE_TYPE = DeviceType.LOAD_SIM
    LABEL = "load simulator"

    def __init__(self, link: Link | Transport, **kwargs):
        super().__init__(link, **kwargs)
        self.assembler = SampleAssembler(1, self._emit_sample)
        self._subscribe("LOAD_TLM", self._on_tlm)
        self._subscribe_blocks({"LOAD_TLM": 0})

    def upload_schedule(self, kind: int, params: Sequence[float], duration_s: float) -> dict:
        """The torque schedule the load simulator applies from START, on its own clock."""
        return self.upload_profile(profile_fields(kind, params, duration_s))

    def _on_tlm(self, values: tuple, frame: Frame) -> None:
        self.assembler.first(values[0], values, frame.host_time_ns)

    def _emit_sample(self, counter: int, parts: list, host_time_ns: int) -> None:
        self._deliver(load_sample(counter, parts, host_time_ns, self.telemetry_hz))

    def _on_frame(self, part: int, values: tuple, frame: Frame) -> None:
        self._on_tlm(values, frame)

    def _emit_columns(self, values, at: int, k: int, host_time_ns: int) -> None:
        """``k`` whole samples from frame ``at`` of a block's decoded ``values``, as load_sample has them."""
        counters = self.assembler.take(k)
        v = values[at:at + k]
        self._deliver_columns({"sample_counter": counters, "t_s": counters / self.telemetry_hz, "torque_cmd_nm": v[:, 1],
                               "torque_meas_nm": v[:, 2], "theta_s_load_rad": v[:, 3],
                               "host_time_ns": np.full(k, host_time_ns, np.int64)}, LoadSample)
