"""``VirtualLoadSim``: the load simulator's firmware, simulated: a torque schedule applied to the flap.

It is coupled to a :class:`~sim_backend.virtual_ema.VirtualEma` (the flap they share), whose
clock drives the simulation: on START the EMA takes this device's schedule into the plant
(:meth:`engage`) and hands every simulated chunk back (:meth:`publish`), which this device sends
as its own telemetry and checks against its torque limit.
"""

from __future__ import annotations

import numpy as np

from drivers import blockcodec, catalogue
from drivers.catalogue import DeviceType, Fault, ProfileField, State, StopCause
from drivers.device_params import LOAD_SIM_DEVICE_PARAMS as DEVICE_PARAMS
from drivers.errors import TransportError
from drivers.link import Link
from drivers.transport import Transport
from profiles import waveforms

from .engine import COL
from .virtual_device import ConfigError, VirtualDevice

DEVICE_DEFAULTS = {name: spec[0] for name, spec in DEVICE_PARAMS.items()}


class VirtualLoadSim(VirtualDevice):
    NODE = catalogue.NODE_LOAD_SIM
    DEVICE_TYPE = DeviceType.LOAD_SIM
    PROFILE_FIELDS = frozenset({ProfileField.KIND, ProfileField.DURATION_S, *catalogue.PROFILE_PARAM_FIELDS})

    def __init__(self, link: Link | Transport, *, serial_number: int = 0x10AD0001, **kwargs):
        super().__init__(link, dict(DEVICE_DEFAULTS), serial_number=serial_number, **kwargs)
        self._tlm = self.link.codec["LOAD_TLM"]
        self._total = 0
        self.samples_sent = 0

    def check_parameter(self, name: str, value: float) -> bool:
        return super().check_parameter(name, value) and value > 0

    def _schedule(self) -> tuple[int, np.ndarray]:
        params = np.zeros(waveforms.MAX_PARAMS)
        for i, field in enumerate(catalogue.PROFILE_PARAM_FIELDS):
            params[i] = self.profile.get(field, 0.0)
        return int(self.profile_value(ProfileField.KIND)), params

    def check_config(self) -> None:
        kind, p = self._schedule()
        if not 0 <= kind < len(waveforms.LOAD_KINDS):
            raise ConfigError(f"load kind {kind} is unknown")
        if not self.profile_value(ProfileField.DURATION_S) > 0:
            raise ConfigError("duration_s must be > 0")
        name = waveforms.LOAD_KINDS[kind]
        peak = {"constant": abs(p[0]), "sinusoid": abs(p[0]) + abs(p[2])}.get(name, 0.0)
        if peak > self.params["torque_limit_nm"]:
            raise ConfigError(f"peak torque {peak:g} N·m exceeds torque_limit_nm", self.index["torque_limit_nm"])

    # --- coupling to the EMA's simulation
    def engage(self, token: int) -> tuple[int, np.ndarray] | None:
        """START with ``token`` reached the flap: our schedule, if we are armed for (or running) that run."""
        with self._lock:
            if token != self.run_token or self.state not in (State.ARMED, State.RUNNING):
                return None
            if self.state == State.ARMED:
                self.set_state(State.RUNNING, StopCause.NONE)
            self._total = int(round(self.profile[ProfileField.DURATION_S] * self.params["telemetry_hz"]))
            return self._schedule()

    def send_error_frames(self, count: int) -> None:
        """Error frames on this device's CAN bus (a planned fault: a disturbed bus)."""
        bus = getattr(self.link.transport, "bus", None)
        if bus is None:
            return
        import can  # only on a CAN bus, which python-can is loaded for already: not with every device's start

        for _ in range(count):
            bus.send(can.Message(arbitration_id=0x20000080, is_error_frame=True, is_extended_id=True,
                                 data=bytes(8)))

    def _send_block(self, rows: np.ndarray, counter: int) -> tuple[int, bool] | None:
        """:meth:`_send_each`'s frames encoded and enveloped in compiled code (drivers/blockcodec.py); None, with
        nothing sent, if a value is one the generated encode raises for."""
        torque = rows[:, COL["load_torque_nm"]]
        over = np.flatnonzero(np.abs(torque) > self.params["torque_limit_nm"])
        if over.size:
            rows, torque = rows[:over[0] + 1], torque[:over[0] + 1]
        n = rows.shape[0]
        values = np.zeros((n, blockcodec.MAX_SIGNALS))
        values[:, 0] = (counter + np.arange(n)) & 0xFFFF
        values[:, 1] = values[:, 2] = torque  # an ideal torque source: the measured torque is the commanded one
        values[:, 3] = rows[:, COL["theta_s_true_rad"]]
        if not self._send_values(np.full(n, self._tlm.frame_id, np.int64), values):
            return None
        return n, bool(over.size)

    def _send_each(self, rows: list, counter: int) -> tuple[int, bool]:
        """Frame by frame through the generated encode: the samples sent, and whether the last was over the limit."""
        encode, frame_id = self._tlm.encode, self._tlm.frame_id
        torque, theta = COL["load_torque_nm"], COL["theta_s_true_rad"]
        limit = self.params["torque_limit_nm"]
        frames = []
        over = False
        for j, r in enumerate(rows):
            # An ideal torque source in simulation: the measured torque is the commanded one.
            frames.append((frame_id, encode(((counter + j) & 0xFFFF, r[torque], r[torque], r[theta]))))
            if abs(r[torque]) > limit:
                over = True
                break
        try:
            self.link.send_encoded(frames)
        except TransportError:
            self.tx_errors += 1
        return len(frames), over

    def publish(self, rows: np.ndarray, counter: int) -> bool:
        """Send telemetry for a simulated chunk; False once the load is off (stopped, faulted, schedule over)."""
        if self.state != State.RUNNING:
            return False
        if self.off_bus:  # still applying torque, but nothing reaches the bus
            self.samples_sent = counter + len(rows)
            return True
        rows = rows[: max(self._total - counter, 0)]
        sent = self._send_block(rows, counter)
        if sent is None:  # a value only the generated encode can say what is wrong with: frame by frame
            sent = self._send_each(rows.tolist(), counter)
        n, over = sent
        self.samples_sent = counter + n
        if over:
            self.trip(Fault.OVER_TORQUE)
            return False
        if self.samples_sent >= self._total:
            with self._lock:
                if self.state == State.RUNNING:
                    self.set_state(State.STOPPING)
                    self.set_state(State.SAFE, StopCause.COMPLETE)
            return False
        return True
