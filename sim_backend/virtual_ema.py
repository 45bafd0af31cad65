"""``VirtualEma``: the EMA's DSP firmware, simulated: it runs the simulation core on its own clock.

On START it generates the uploaded reference, runs plant and controller (sim_backend.engine) in
chunks, and sends four telemetry frames per sample. It trips on overcurrent and over-travel, and
its heartbeat watchdog (virtual_device) puts it in the fault state when the host goes quiet. The
load simulator, when one is coupled (``load_sim``), applies its torque schedule to the same flap.
"""

from __future__ import annotations

import os
import re
import signal
import threading

import numpy as np

from drivers import blockcodec, catalogue
from drivers.catalogue import FRAME_D, DeviceType, Fault, ProfileField, State, StopCause
from drivers.device_params import EMA_DEVICE_PARAMS as DEVICE_PARAMS
from drivers.errors import TransportError
from drivers.link import Link
from drivers.stalls import CLOCK
from drivers.transport import Transport
from profiles import waveforms
from profiles.model import CONTROLLERS

from .engine import COL, Scenario, Simulation
from .errors import ParameterError
from .faults import CorruptingPort, FaultPlan, Injector
from .params import SimParams
from .virtual_device import NO_DETAIL, ConfigError, VirtualDevice
from .virtual_scope import ScopeServer

# Firmware defaults of the parameters that are the device's own, not the simulation's.
DEVICE_DEFAULTS = {name: spec[0] for name, spec in DEVICE_PARAMS.items()}
FAST_CHUNK_SAMPLES = 100  # as fast as possible: samples per compiled call and write (abort latency 100 ms of device time)
RUN_AHEAD_BYTES = 2048  # about 35 samples of four frames: 35 ms of device time in flight on the line
WATCHDOG_RAMP_S = 0.02  # heartbeat timeout while running: i_q*'s limit to zero over this, then power stage off


class VirtualEma(VirtualDevice):
    NODE = catalogue.NODE_EMA
    DEVICE_TYPE = DeviceType.EMA
    PROFILE_FIELDS = frozenset({ProfileField.KIND, ProfileField.CONTROLLER, ProfileField.DURATION_S,
                                *catalogue.PROFILE_PARAM_FIELDS})

    def __init__(self, link: Link | Transport, rig: SimParams | None = None, *, realtime: bool = False,
                 load_sim=None, serial_number: int = 0xE0A0001, faults: FaultPlan | None = None, **kwargs):
        """``faults``: a plan (sim_backend/faults.py) carried out on this device's clock, run after run."""
        self.rig = rig or SimParams()  # the simulated hardware (plant, sensors, inverter)
        self.fault_plan = faults
        self.injector = Injector(None)
        self._t_s = 0.0  # device time of the sample being simulated
        self.realtime = realtime
        self.load_sim = load_sim
        self.samples_sent = 0
        self.bench_pid: int | None = None  # the bench's process when it is not this one (bench sim-device)
        self.watchdog_trip: tuple[int, float | None] | None = None  # (sample, last heartbeat's device time)
        # Fault injection, for tests of the host's monitors: "mute" silences telemetry (a cut cable),
        # "drop_every" = N leaves frame C out of every Nth sample (a lossy bus).
        self.inject: dict[str, object] = {"mute": False, "drop_every": 0}
        self._halt = threading.Event()
        self._runner: threading.Thread | None = None
        self._every = 10  # current-loop periods per telemetry sample, set at each run's start
        self._period = 0  # the next current-loop period to simulate
        self._tripped_row = 0  # the telemetry row of the chunk at which a trip was found
        super().__init__(link, {**self.rig.dsp_values(), **DEVICE_DEFAULTS}, serial_number=serial_number, **kwargs)
        self.scope = ScopeServer(self)  # the capture buffer (docs/protocol.md, "Scope")
        codec = self.link.codec
        self._tlm = [codec[n] for n in ("EMA_TLM_A", "EMA_TLM_B", "EMA_TLM_C")]
        self._tlm_ids = [m.frame_id for m in self._tlm]
        # each frame's channels after its counter or sequence, as _send_each puts them (D: any controller's)
        self._tlm_columns = [[COL[c] for c in cols] for cols in (
            ("theta_s_rad", "theta_s_ref_rad"), ("theta_rad", "omega_rad_s", "omega_s_rad_s"),
            ("i_q_a", "i_q_ref_a", "i_d_a", "voltage_saturated", "current_saturated"),
            ("u_q_v", "u_d_v", "ctrl_a", "ctrl_b"))]
        self._frame_d = {controller: codec[name] for controller, name in FRAME_D.items()}
        Simulation(self.rig, "pid", Scenario(0, np.zeros(waveforms.MAX_PARAMS)))  # load the compiled kernel now

    # --- configuration
    def check_parameter(self, name: str, value: float) -> bool:
        if not super().check_parameter(name, value):
            return False
        if name in DEVICE_DEFAULTS:
            return value > 0
        try:
            self.rig.with_dsp_values({name: value})
        except ParameterError:
            return False
        return True

    def dsp_params(self) -> SimParams:
        return self.rig.with_dsp_values({n: self.params[n] for n in SimParams.dsp_names()})

    def check_config(self) -> None:
        try:
            dsp = self.dsp_params()
        except ParameterError as err:
            raise ConfigError(str(err), self._index_in(str(err))) from err
        ratio = dsp.current_loop_hz / self.params["telemetry_hz"]
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError("telemetry_hz must divide current_loop_hz", self.index["telemetry_hz"])
        kind = int(self.profile_value(ProfileField.KIND))
        if not 0 <= kind < len(waveforms.REFERENCE_KINDS):
            raise ConfigError(f"reference kind {kind} is unknown")
        if not 0 <= int(self.profile_value(ProfileField.CONTROLLER)) < len(CONTROLLERS):
            raise ConfigError("controller code is unknown")
        if not self.profile_value(ProfileField.DURATION_S) > 0:
            raise ConfigError("duration_s must be > 0")

    def _index_in(self, message: str) -> int:
        for name in re.findall(r"'([a-z0-9_]+)'", message):
            if name in self.index:
                return self.index[name]
        return NO_DETAIL

    def _arm(self, command: int, token: int) -> None:
        super()._arm(command, token)
        if self.state == State.ARMED:  # the capture is armed with the run
            self.scope.arm(CONTROLLERS[int(self.profile[ProfileField.CONTROLLER])], self.dsp_params().current_loop_hz)

    # --- running
    def begin(self) -> None:
        self._halt.clear()
        self.injector = Injector(self.fault_plan)
        self._runner = threading.Thread(target=self._run, args=(self.run_token,), name="VirtualEma run", daemon=True)
        self._runner.start()

    def halt(self) -> None:
        self._halt.set()
        self.scope.capture.finish()  # before the state leaves running: an upload may be asked for at once

    def trip(self, fault: Fault) -> None:
        with self._lock:  # a fault trigger fires at the period the fault stops the run
            self.scope.capture.trigger_now(self._period)
        super().trip(fault)

    def _build(self, token: int) -> tuple[Simulation, int, object]:
        dsp = self.dsp_params()
        telemetry_hz = self.params["telemetry_hz"]
        ref = np.zeros(waveforms.MAX_PARAMS)
        for i, field in enumerate(catalogue.PROFILE_PARAM_FIELDS):
            ref[i] = self.profile.get(field, 0.0)
        load = self.load_sim.engage(token) if self.load_sim is not None else None
        load_kind, load_params = (load if load is not None else (0, np.zeros(waveforms.MAX_PARAMS)))
        scenario = Scenario(int(self.profile[ProfileField.KIND]), ref, load_kind, load_params)
        controller = CONTROLLERS[int(self.profile[ProfileField.CONTROLLER])]
        self._every = int(round(dsp.current_loop_hz / telemetry_hz))
        self._period = 0
        # a capture needs every current-loop period; telemetry takes every _every-th of them
        log_every = 1 if self.scope.capture.recording else self._every
        sim = Simulation(self.rig, controller, scenario, log_every=log_every, dsp_params=dsp)
        total = int(round(self.profile[ProfileField.DURATION_S] * telemetry_hz))
        return sim, total, load

    def _run(self, token: int) -> None:
        try:
            sim, total, load = self._build(token)
        except Exception:  # firmware never dies silently: report it as a fault
            self.trip(Fault.INTERNAL)
            raise
        d_codec = self._frame_d[sim.controller]
        chunk = 1 if self.realtime else FAST_CHUNK_SAMPLES
        period_s = 1.0 / self.params["telemetry_hz"]
        trip_a, travel = self.params["overcurrent_trip_a"], self.params["travel_limit_rad"]
        counter = 0
        t0 = CLOCK.now()
        while counter < total and not self._halt.is_set():
            self._t_s = counter * period_s
            for planned in self.injector.due(self._t_s):
                if self._inject(planned, sim) == "stop":
                    return
            if self.injector.runaway is not None:
                since_s, rate = self.injector.runaway
                if load is not None:
                    sim.set_load(1, np.array([rate * (self._t_s - since_s)] + [0.0] * (waveforms.MAX_PARAMS - 1)))
            # the device's clock (drivers.stalls: it stops while the device is not running): in real time sample
            # k is due at t0 + k T, however late this thread runs; as fast as possible, now
            now = t0 + counter * period_s if self.realtime else None
            if self.heartbeat_lost(now):  # first: the load simulator's trip would abort the EMA on a shared bus
                self._watchdog_stop(sim, counter, d_codec, t0, period_s)
                return
            if load is not None and self.load_sim.heartbeat_lost(now):
                self.load_sim.trip(Fault.WATCHDOG)
            if load is not None and self.load_sim.state != State.RUNNING:  # its torque off from this sample
                sim.set_load(0, np.zeros(waveforms.MAX_PARAMS))
                load = None
            n = min(chunk, total - counter)
            log = sim.advance(n * self._every)
            rows = self._telemetry_rows(sim, log)
            fault = self._send_telemetry(rows, counter, d_codec, trip_a, travel)
            self._feed_scope(sim, log, counter, fault)
            if load is not None and not self.load_sim.publish(rows, counter):
                sim.set_load(0, np.zeros(waveforms.MAX_PARAMS))
                load = None
            counter += n
            self.samples_sent = counter
            if fault is not None:
                self.trip(fault)
                return
            if self.realtime:
                self._pace(t0 + counter * period_s)
            else:
                self._hold_back()
        with self._lock:
            if self.state == State.RUNNING and not self._halt.is_set():
                self.scope.capture.finish()
                self.set_state(State.STOPPING)
                self.set_state(State.SAFE, StopCause.COMPLETE)

    def _telemetry_rows(self, sim: Simulation, log: np.ndarray) -> np.ndarray:
        """The telemetry samples of a chunk, a row each: every _every-th period when the log has them all (a capture)."""
        return np.ascontiguousarray((log[:, ::self._every] if sim.log_every == 1 and self._every > 1 else log).T)

    def _feed_scope(self, sim: Simulation, log: np.ndarray, counter: int, fault: Fault | None) -> None:
        """The chunk's periods into the capture: up to the trip sample if one tripped (the trigger sample of
        a fault capture; the periods simulated after it were never run by the device)."""
        k0 = counter * self._every
        if sim.log_every != 1:  # no capture recording: nothing to feed, and no lock taken
            self._period = k0 + log.shape[1] * self._every
            return
        with self._lock:
            if fault is None:
                self.scope.capture.feed(log, k0)
            else:
                trip = self._tripped_row * self._every
                self.scope.capture.feed(log[:, :trip], k0)
                self.scope.capture.trigger_now(k0 + trip)
                self.scope.capture.feed(log[:, trip:trip + 1], k0 + trip)
            self._period = k0 + log.shape[1]
            if self._every > 1 and not self.scope.capture.recording:
                sim.log_every = self._every  # the capture is full: telemetry's rate from the next chunk on

    def _inject(self, planned, sim: Simulation) -> str | None:
        """Carry out a planned fault now (docs/RELIABILITY.md); "stop" ends the run loop."""
        kind, args, inj = planned.kind, planned.args, self.injector
        device = self if args.get("device", "ema") == "ema" else self.load_sim
        if kind == "drop_telemetry":
            inj.drop_samples += args["samples"]
        elif kind == "stall_telemetry":
            inj.mute_until_s = self._t_s + args["duration_s"]
        elif kind == "corrupt_serial":
            until_s = self._t_s + args["duration_s"]
            transport = self.link.transport
            transport.port = CorruptingPort(transport.port, args["rate"], lambda: self._t_s < until_s)
        elif kind == "can_error_frames":
            self.load_sim.send_error_frames(args["count"])
        elif kind == "bus_off":
            self.load_sim.off_bus = True
        elif kind == "device_reset":
            device.reset()
            if device is self:
                return "stop"
        elif kind == "device_fault":
            device.trip(Fault[args["code"].upper()])
            if device is self:
                return "stop"
        elif kind == "torque_runaway":
            inj.runaway = (self._t_s, args["rate_nm_per_s"])
        elif kind == "serial_vanish":
            self.link.transport.port.close()
        elif kind == "kill":  # the bench never receives this sample; in its process this is the devices' end too
            pid = self.bench_pid or os.getpid()
            if args["target"] == "group":
                os.killpg(os.getpgid(pid), signal.SIGKILL)
            os.kill(pid, signal.SIGKILL)  # in a process of their own the devices run on, until their watchdog trips
        return None

    def close(self) -> None:
        self.scope.close()
        super().close()

    def _hold_back(self) -> None:
        """As fast as possible, but no further ahead of the host than RUN_AHEAD_BYTES unread on the line:
        a medium with no speed of its own (a pty) would otherwise hold a second of samples in flight."""
        port = getattr(self.link.transport, "port", None)
        try:
            while getattr(port, "out_waiting", 0) > RUN_AHEAD_BYTES and not self._halt.is_set():
                self._halt.wait(0.001)
        except OSError:  # the port is gone (a planned serial_vanish): nothing to wait for
            pass

    def _pace(self, due: float) -> None:
        """Wait for device time ``due``; woken late, the device was not running and its clock stops for it."""
        delay = due - CLOCK.now()
        if delay > 0:
            deadline = CLOCK.deadline(delay)
            self._halt.wait(delay)
            CLOCK.woke(deadline)

    def _watchdog_stop(self, sim: Simulation, counter: int, d_codec, t0: float, period_s: float) -> None:
        """The host went quiet: stopping, i_q*'s limit ramped to zero over WATCHDOG_RAMP_S (telemetry on),
        then the power stage off and fault watchdog latched (docs/protocol.md, "Watchdog")."""
        with self._lock:
            if self.state != State.RUNNING or self._halt.is_set():
                return
            self.set_state(State.STOPPING)
        self.watchdog_trip = (counter, (self.last_heartbeat - t0) if self.realtime else None)
        if self.load_sim is not None:  # the flap's drive is stopping: the load comes off with it
            self.load_sim.stop(StopCause.ABORT)
        sim.set_load(0, np.zeros(waveforms.MAX_PARAMS))
        with self._lock:  # the watchdog's trip sample is a fault capture's trigger; the ramp follows it
            self.scope.capture.trigger_now(counter * self._every)
        steps = max(int(round(WATCHDOG_RAMP_S / period_s)), 1)
        i_max = sim.dsp_params.i_max_a
        for j in range(steps):
            if self._halt.is_set():
                break
            sim.limit_current(i_max * (steps - 1 - j) / steps)  # the last ramp sample runs at zero current
            log = sim.advance(self._every)
            self._send_telemetry(self._telemetry_rows(sim, log), counter, d_codec, float("inf"), float("inf"))
            self._feed_scope(sim, log, counter, None)
            counter += 1
            self.samples_sent = counter
            if self.realtime:
                self._pace(t0 + counter * period_s)
        self.trip(Fault.WATCHDOG)

    def _send_telemetry(self, rows: np.ndarray, counter: int, d_codec, trip_a: float, travel: float) -> Fault | None:
        """Four frames per sample (A, B, C, D), up to and including a sample that trips; the fault, if one did."""
        inj = self.injector
        if (not (inj.drop_samples or self.inject["drop_every"] or self.inject["mute"])
                and not (rows.shape[0] and inj.muted(rows[0, COL["t_s"]]))):  # no planned fault leaves any out
            sent = self._send_block(rows, counter, d_codec, trip_a, travel)
            if sent is not False:
                return sent
        return self._send_each(rows.tolist(), counter, d_codec, trip_a, travel)

    def _send_block(self, rows: np.ndarray, counter: int, d_codec, trip_a: float, travel: float) -> Fault | None | bool:
        """:meth:`_send_each`'s frames, encoded and enveloped in compiled code (drivers/blockcodec.py); False if
        a value is one only the generated encode can say what is wrong with (it raises), and nothing was sent."""
        fault = None
        over_current = np.abs(rows[:, COL["i_q_a"]]) > trip_a
        tripped = np.flatnonzero(over_current | (np.abs(rows[:, COL["theta_s_rad"]]) > travel))
        if tripped.size:  # the samples up to the first that trips, that one included
            j = int(tripped[0])
            fault = Fault.OVERCURRENT if over_current[j] else Fault.OVER_TRAVEL
            self._tripped_row = j
            rows = rows[:j + 1]
        n = rows.shape[0]
        k = counter + np.arange(n)
        seq = k & 0xFF
        values = np.zeros((n, 4, blockcodec.MAX_SIGNALS))
        for frame, columns in enumerate(self._tlm_columns):
            for m, col in enumerate(columns):
                values[:, frame, m + 1] = rows[:, col]
        values[:, 0, 0] = k & 0xFFFF
        values[:, 1:, 0] = seq[:, None]
        values[:, 2, 4:6] = np.trunc(values[:, 2, 4:6])  # the saturation flags, as int() of the sample's
        ids = np.tile(np.array([*self._tlm_ids, d_codec.frame_id], np.int64), n)
        return fault if self._send_values(ids, values.reshape(4 * n, -1)) else False

    def _send_each(self, rows: list, counter: int, d_codec, trip_a: float, travel: float) -> Fault | None:
        """Frame by frame through the generated encode: where planned faults leave samples or frames out."""
        a, b, c = self._tlm[0].encode, self._tlm[1].encode, self._tlm[2].encode
        d = d_codec.encode
        ia, ib, ic, idd = self._tlm[0].frame_id, self._tlm[1].frame_id, self._tlm[2].frame_id, d_codec.frame_id
        th_s, th_ref, th, om, om_s = COL["theta_s_rad"], COL["theta_s_ref_rad"], COL["theta_rad"], COL["omega_rad_s"], COL["omega_s_rad_s"]
        iq, iq_ref, i_d, vsat, isat = COL["i_q_a"], COL["i_q_ref_a"], COL["i_d_a"], COL["voltage_saturated"], COL["current_saturated"]
        uq, ud, ca, cb = COL["u_q_v"], COL["u_d_v"], COL["ctrl_a"], COL["ctrl_b"]
        frames = []
        fault = None
        drop_every = int(self.inject["drop_every"])
        inj, t_col = self.injector, COL["t_s"]
        for j, r in enumerate(rows):
            k = counter + j
            if inj.drop_samples > 0 or inj.muted(r[t_col]):  # planned faults: whole samples left out
                inj.drop_samples = max(inj.drop_samples - 1, 0)
            else:
                seq = k & 0xFF
                frames.append((ia, a((k & 0xFFFF, r[th_s], r[th_ref]))))
                frames.append((ib, b((seq, r[th], r[om], r[om_s]))))
                if not (drop_every and k % drop_every == drop_every - 1):
                    frames.append((ic, c((seq, r[iq], r[iq_ref], r[i_d], int(r[vsat]), int(r[isat])))))
                frames.append((idd, d((seq, r[uq], r[ud], r[ca], r[cb]))))
            if abs(r[iq]) > trip_a:
                fault = Fault.OVERCURRENT
            elif abs(r[th_s]) > travel:
                fault = Fault.OVER_TRAVEL
            if fault is not None:
                self._tripped_row = j
                break
        if self.inject["mute"]:
            return fault
        try:
            self.link.send_encoded(frames)
        except TransportError:
            self.tx_errors += 1
        return fault
