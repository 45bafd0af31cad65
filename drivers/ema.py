"""``EmaClient``: the EMA's DSP from the host, with its telemetry assembled into :class:`EmaSample` values."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from . import catalogue
from .catalogue import FRAME_D, DeviceType, ProfileField
from .device import DeviceClient, profile_fields
from .link import Link
from .telemetry import EmaSample, SampleAssembler
from .transport import Frame, Transport

# Frame D exists once per controller (catalogue.FRAME_D): the same slots, each with its own scaling.
TELEMETRY_PARTS = {"EMA_TLM_A": 0, "EMA_TLM_B": 1, "EMA_TLM_C": 2, **{name: 3 for name in FRAME_D.values()}}


def ema_sample(counter: int, parts: list, host_time_ns: int, telemetry_hz: float) -> EmaSample:
    """An EMA sample from its four decoded frames (A, B, C, D)."""
    a, b, c, d = parts
    return EmaSample(counter, counter / telemetry_hz, a[1], a[2], b[1], b[2], b[3], c[1], c[2], c[3], c[4], c[5],
                     d[1], d[2], d[3], d[4], host_time_ns)


def controller_term_signals(controller: str) -> tuple:
    """Frame D's two signals that carry the controller's terms (EmaSample's ctrl_a, ctrl_b): name, unit, scaling."""
    from .link import default_codec

    return default_codec()[FRAME_D[controller]].signals[3:5]


def controller_terms(controller: str) -> tuple[str, str]:
    """The names of the controller's two telemetry terms (ctrl_a, ctrl_b), as frame D calls them."""
    return tuple(s.name for s in controller_term_signals(controller))


class EmaClient(DeviceClient):
    NODE = catalogue.NODE_EMA
    DEVICE_TYPE = DeviceType.EMA
    LABEL = "EMA"

    def __init__(self, link: Link | Transport, **kwargs):
        super().__init__(link, **kwargs)
        self.assembler = SampleAssembler(4, self._emit_sample)
        self._subscribe("EMA_TLM_A", self._on_a)
        for name, index in TELEMETRY_PARTS.items():
            if index:
                self._subscribe(name, self._part_handler(index))
        self._subscribe_blocks(TELEMETRY_PARTS)

    def upload_reference(self, kind: int, params: Sequence[float], duration_s: float, controller: int) -> dict:
        """The profile the DSP generates on its own clock: reference kind and parameters, and the controller."""
        return self.upload_profile(profile_fields(kind, params, duration_s, {ProfileField.CONTROLLER: controller}))

    def _on_a(self, values: tuple, frame: Frame) -> None:
        self.assembler.first(values[0], values, frame.host_time_ns)

    def _part_handler(self, index: int):
        part = self.assembler.part
        return lambda values, frame: part(index, values[0], values)

    def _emit_sample(self, counter: int, parts: list, host_time_ns: int) -> None:
        self._deliver(ema_sample(counter, parts, host_time_ns, self.telemetry_hz))

    def _on_frame(self, part: int, values: tuple, frame: Frame) -> None:
        if part == 0:
            self._on_a(values, frame)
        else:
            self.assembler.part(part, values[0], values)

    def _emit_columns(self, values, at: int, k: int, host_time_ns: int) -> None:
        """``k`` whole samples from frame ``at`` of a block's decoded ``values`` (A, B, C, D each), as ema_sample has them."""
        counters = self.assembler.take(k)
        a, b, c, d = (values[at + i:at + 4 * k:4] for i in range(4))
        self._deliver_columns({
            "sample_counter": counters, "t_s": counters / self.telemetry_hz, "theta_s_rad": a[:, 1],
            "theta_s_ref_rad": a[:, 2], "theta_rad": b[:, 1], "omega_rad_s": b[:, 2], "omega_s_rad_s": b[:, 3],
            "i_q_a": c[:, 1], "i_q_ref_a": c[:, 2], "i_d_a": c[:, 3], "voltage_saturated": c[:, 4].astype(np.int64),
            "current_saturated": c[:, 5].astype(np.int64), "u_q_v": d[:, 1], "u_d_v": d[:, 2], "ctrl_a": d[:, 3],
            "ctrl_b": d[:, 4], "host_time_ns": np.full(k, host_time_ns, np.int64)}, EmaSample)

