"""``EmaClient``: the EMA's DSP from the host, with its telemetry assembled into :class:`EmaSample` values."""

from __future__ import annotations

from collections.abc import Sequence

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
