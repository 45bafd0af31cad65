"""One test run, as DESIGN.md's state machine: connect, identify, configure with readback, arm, one
synchronous start, monitor, stop, safe; recorded to one MCAP file.

Every way out of *running* (the profile's end, a monitor, Ctrl-C, SIGTERM, SIGHUP, an exception
anywhere) goes through :meth:`Runner._finish`: ABORT on every link, wait for the safe state, record why the
run ended, close the log readable. Monitors run on the link threads as samples arrive and raise a
flag; the main thread acts on the first one.
"""

from __future__ import annotations

import enum
import gc
import random
import threading
import time
import traceback

from drivers.catalogue import AbortReason, HostState, State, StopCause
from drivers.device import abort_all, start_all
from drivers.dsp_params import DspParams
from drivers.errors import DriverError
from drivers.stalls import CLOCK, WAIT_RUNNING_MAX_S
from drivers.telemetry import EmaSample, LoadSample
from profiles import envelope
from profiles.model import Profile

from . import metrics_stream, schemas
from . import scope as scope_mod
from .config import BenchConfig
from .devices import Devices
from .errors import BenchError
from .judge import judge, metrics_for_signals
from .listener import Broadcast, Event, Listener, RunStart
from .metrics import Metrics
from .recorder import Recorder
from .runresult import EndCause, RunResult, dropped  # EndCause, RunResult: the runner's callers import them here too
from .scope_data import with_hf
from .signals import Interrupted, StopSignals
from .spool import SampleSpool
from .upload import upload


class RunState(enum.Enum):
    IDLE = "idle"
    CONNECTED = "connected"
    CONFIGURED = "configured"
    ARMED = "armed"
    RUNNING = "running"
    STOPPING = "stopping"
    SAFE = "safe"
    FAULTED = "faulted"


ABORT_REASON = {
    EndCause.COMPLETE: AbortReason.END_OF_PROFILE, EndCause.SOFT_LIMIT: AbortReason.SOFT_LIMIT,
    EndCause.TELEMETRY_TIMEOUT: AbortReason.TELEMETRY_TIMEOUT, EndCause.DEVICE_FAULT: AbortReason.DEVICE_FAULT,
    EndCause.DROPPED_SAMPLES: AbortReason.DROPPED_SAMPLES, EndCause.OPERATOR: AbortReason.OPERATOR,
    EndCause.TERMINATED: AbortReason.OPERATOR, EndCause.HOST_ERROR: AbortReason.HOST_ERROR,
    EndCause.LOG_FAILED: AbortReason.HOST_ERROR, EndCause.LINK_LOST: AbortReason.HOST_ERROR,
    EndCause.REFUSED: AbortReason.UNSPECIFIED,
}
SAFE_WAIT_S = 2.0
LINK_FAILURES = {"io_error", "bus_off"}  # transport events that end a run at once
ERROR_FRAME_BUDGET = 10  # error frames in a run beyond this: the bus is not fit to run on
START_GRACE_S = 0.5  # the first sample may take this long after START (a device loading its kernel)
MONITOR_PERIOD_S = 0.01  # the run monitor checks the devices and the telemetry this often
CATCH_UP_S = 0.05  # a telemetry timeout about to end the run waits at most this for what is on the line to be read
READER_SETTLE_S = 0.005  # ... and at least this, for a batch the reader has taken to reach the runner


class EnvelopeRefused(BenchError):
    pass


class LogUnwritable(BenchError):
    """The log could not be written before anything moved: the run is refused."""


def actuator_of(params: DspParams) -> envelope.Actuator:
    p = params
    return envelope.Actuator(
        gear_ratio=p.gear_ratio, torque_constant_nm_per_a=p.torque_constant_nm_per_a,
        back_emf_v_s_per_rad=p.pole_pairs * p.flux_wb, pole_pairs=p.pole_pairs, r_ohm=p.r_ohm, l_h=p.l_h,
        v_max_v=p.v_max_v, i_max_a=p.i_max_a, j_motor_side_kgm2=p.j_motor_kgm2 + p.j_flap_kgm2 / p.gear_ratio**2,
        b_motor_side_nms_per_rad=p.b_motor_nms_per_rad + p.b_flap_nms_per_rad / p.gear_ratio**2,
    )


class Runner:
    def __init__(self, devices: Devices, config: BenchConfig, recorder: Recorder, *, force_envelope: bool = False,
                 listeners: tuple[Listener, ...] = (), signals: StopSignals | None = None):
        """``listeners``: the run's outputs beside the recorder and the metrics spool (the Rerun stream,
        the console), told of everything as the recorder is (bench/listener.py); their caller closes
        them. ``signals``: the CLI's stop signals, held while the run is finished."""
        self.signals = signals
        self.devices = devices
        self.config = config
        self.recorder = recorder
        self.force_envelope = force_envelope
        self.spool = SampleSpool()  # the samples as recorded, for the metrics
        self.listeners = Broadcast([recorder, self.spool, *listeners])
        # device time of each device's latest sample: a device's event goes on the timeline at its own
        # device's time (its status frames follow its samples on its link, in order); the host's at the EMA's
        self._t_s = {"ema": 0.0, "load_sim": 0.0}
        self.state = RunState.IDLE
        self._flag = threading.Event()
        self._cause: tuple[EndCause, str] | None = None
        self._last_sample = 0.0
        self._last_load_sample = 0.0
        self._stalls: list[float] = []  # seconds the bench did not run, per stall seen while monitoring
        self._error_frames = 0
        self._boot: dict[str, int] = {}  # boot counter of each device at connect: a change is a reset
        self.ema_samples = 0
        self.load_samples = 0
        self.readback: dict[str, float] = {}
        self._scope: scope_mod.Session | None = None  # the capture buffer's session, from upload to collection
        self._started = False  # START was sent: a capture may exist
        self.capture = None
        self._controller = ""  # the run's, once it starts: it names the scope's controller terms
        self._collecting = False  # the garbage collector was on before the run (it is off while running)
        self.expected = 0  # samples the profile should yield, known once the telemetry rate is read back
        limits = config.limits
        self._travel, self._current, self._torque = limits.travel_rad, limits.current_a, limits.load_torque_nm
        recorder.on_failure = lambda reason: self._stop_for(EndCause.LOG_FAILED, reason)  # a run not recorded stops
        self.spool.on_failure = recorder.on_failure

    # --- monitors (link threads)
    def _stop_for(self, cause: EndCause, detail: str) -> None:
        if self._cause is None:
            self._cause = (cause, detail)
            self._flag.set()

    def _on_ema(self, s: EmaSample, listeners: bool = True) -> None:
        if listeners:  # else: a block's breaching sample, its block counted and told already
            self.listeners.on_ema(s)
            self._t_s["ema"] = s.t_s
            self.ema_samples += 1
            self._last_sample = CLOCK.now()
        if abs(s.theta_s_rad) > self._travel:
            self._stop_for(EndCause.SOFT_LIMIT, f"|theta_s| = {abs(s.theta_s_rad):.4g} rad > travel_rad {self._travel:g}"
                           f" at t = {s.t_s:.3f} s")
        elif abs(s.i_q_a) > self._current:
            self._stop_for(EndCause.SOFT_LIMIT, f"|i_q| = {abs(s.i_q_a):.4g} A > current_a {self._current:g}"
                           f" at t = {s.t_s:.3f} s")

    def _on_ema_columns(self, c: dict) -> None:
        """A block of EMA samples (a read's worth): as :meth:`_on_ema` for each, the first breach named."""
        self.listeners.on_ema_columns(c)
        self._t_s["ema"] = float(c["t_s"][-1])
        self.ema_samples += len(c["t_s"])
        self._last_sample = CLOCK.now()
        breach = (abs(c["theta_s_rad"]) > self._travel) | (abs(c["i_q_a"]) > self._current)
        if breach.any():
            i = int(breach.argmax())
            self._on_ema(EmaSample(*(c[f][i].item() for f in EmaSample._fields)), listeners=False)

    def _on_load_columns(self, c: dict) -> None:
        self.listeners.on_load_columns(c)
        self._t_s["load_sim"] = float(c["t_s"][-1])
        self.load_samples += len(c["t_s"])
        self._last_load_sample = CLOCK.now()
        over = abs(c["torque_meas_nm"]) > self._torque
        if over.any():
            i = int(over.argmax())
            self._on_load(LoadSample(*(c[f][i].item() for f in LoadSample._fields)), listeners=False)

    def _on_load(self, s: LoadSample, listeners: bool = True) -> None:
        if listeners:
            self.listeners.on_load(s)
            self._t_s["load_sim"] = s.t_s
            self.load_samples += 1
            self._last_load_sample = CLOCK.now()
        if abs(s.torque_meas_nm) > self._torque:
            self._stop_for(EndCause.SOFT_LIMIT, f"|load torque| = {abs(s.torque_meas_nm):.4g} N·m > load_torque_nm"
                           f" {self._torque:g} at t = {s.t_s:.3f} s")

    def _device_event(self, source: str):
        def handler(event) -> None:
            self._event(source, event.kind, event.detail)
            if self.state not in (RunState.ARMED, RunState.RUNNING):
                return
            if event.kind == "fault":
                self._stop_for(EndCause.DEVICE_FAULT, f"{source} fault: {event.detail}")
            elif event.kind == "transport" and event.detail.split(":")[0] in LINK_FAILURES:
                self._stop_for(EndCause.LINK_LOST, f"{source} link: {event.detail}")
            elif event.kind == "transport" and event.detail.startswith("error_frame"):
                self._error_frames += 1
                if self._error_frames > ERROR_FRAME_BUDGET:
                    self._stop_for(EndCause.LINK_LOST, f"{self._error_frames} error frames on the {source} bus"
                                                       f" (budget {ERROR_FRAME_BUDGET})")
        return handler

    def _event(self, source: str, kind: str, detail: str = "", state: str = "") -> None:
        self.listeners.on_event(Event.now(self._t_s.get(source, self._t_s["ema"]), source, kind, detail, state))

    def _set_state(self, state: RunState, detail: str = "") -> None:
        self.state = state
        host_state = HostState[state.name] if state.name in HostState.__members__ else HostState.SAFE
        for link in self.devices.links.values():
            link.host_state = int(host_state)  # carried by the heartbeat
        self._event("host", "state", detail, state.value)

    # --- the run
    def run(self, profile: Profile, params: DspParams, controller: str | None = None) -> RunResult:
        controller = controller or profile.controller
        t0 = time.perf_counter()
        cause, detail = EndCause.HOST_ERROR, ""
        reraise: BaseException | None = None
        try:
            try:
                self._start(profile, params, controller)
                cause, detail = self._monitor(self.expected)
            finally:  # from here on a signal is only remembered: nothing may cut the finishing short
                if self.signals is not None:
                    self.signals.hold()
        except EnvelopeRefused as err:
            cause, detail, reraise = EndCause.REFUSED, str(err), err
        except LogUnwritable as err:
            cause, detail, reraise = EndCause.LOG_FAILED, str(err), err
        except Interrupted as err:
            cause, detail = (EndCause.OPERATOR if err.by_operator else EndCause.TERMINATED), err.describe()
        except KeyboardInterrupt:  # no handler installed (a library caller): Python's own Ctrl-C
            cause, detail = EndCause.OPERATOR, "interrupted (Ctrl-C, SIGINT)"
        except (DriverError, BenchError) as err:  # a BenchError here: a check before anything moved (the scope's)
            cause, detail = EndCause.HOST_ERROR, str(err)
            if self.state in (RunState.IDLE, RunState.CONNECTED, RunState.CONFIGURED):
                reraise = err  # nothing moved: a configuration or connection problem, reported as bad input
        except Exception as err:
            cause, detail = EndCause.HOST_ERROR, f"{type(err).__name__}: {err}"
            self._event("host", "exception", traceback.format_exc())
        gc.unfreeze()
        if self._collecting:
            gc.enable()
        try:
            result = self._finish(cause, detail, profile, controller, self.expected, t0, self.readback)
        finally:
            self.spool.close()
        if reraise is not None:
            raise reraise
        return result

    def _start(self, profile: Profile, params: DspParams, controller: str) -> None:
        """Everything before the monitor: listeners, connect, envelope, upload with readback, arm, START."""
        d = self.devices
        self._controller = controller
        d.ema.add_sample_listener(self._on_ema, self._on_ema_columns)
        d.load.add_sample_listener(self._on_load, self._on_load_columns)
        d.ema.add_listener(self._device_event("ema"))
        d.load.add_listener(self._device_event("load_sim"))
        for link in d.links.values():
            self.recorder.attach(link, link.name)
        self._connect(controller)
        self._check_envelope(profile, params)
        self.readback = upload(d.ema, d.load, profile, params, controller)
        self._scope = scope_mod.Session(d.ema.link, scope_mod.spec_of(profile, controller), timeout_s=d.ema.timeout_s,
                                        event=lambda kind, detail: self._event("host", kind, detail))
        self._scope.configure()
        self.recorder.metadata("parameters", self.readback)
        self.expected = int(round(profile.duration_s * d.ema.telemetry_hz))
        self._set_state(RunState.CONFIGURED)
        try:  # everything so far on disk: a run that cannot be recorded must not move
            self.recorder.check()
        except BenchError as err:
            raise LogUnwritable(f"{err}; nothing moved") from err
        token = random.getrandbits(32)
        d.ema.arm(token)
        d.load.arm(token)
        self._set_state(RunState.ARMED)
        # Full garbage-collector passes took 40-100 ms here, every thread stopped meanwhile: long enough
        # for a telemetry timeout or a late heartbeat. Freeze what is set up, and collect no cycles
        # while running (the run's objects are freed by reference counting); collected after the run.
        gc.freeze()
        self._collecting = gc.isenabled()
        gc.disable()
        self._last_sample = self._last_load_sample = CLOCK.now() + START_GRACE_S
        self._set_state(RunState.RUNNING)
        self._started = True
        start_all([d.ema, d.load], token)

    def _connect(self, controller: str) -> None:
        d = self.devices
        identities = {}
        for label, client in (("ema", d.ema), ("load_sim", d.load)):
            ident = client.connect()
            self._boot[label] = client.status.boot_counter
            identity = {
                "device_type": ident.device_type.name.lower(), "protocol": "%d.%d" % ident.protocol,
                "serial_number": f"0x{ident.serial_number:08X}", "hw_revision": ident.hw_revision,
                "firmware": client.status.firmware_version, "boot_counter": client.status.boot_counter,
                "link": client.link.name, "heartbeat_scheduling": client.link.heartbeat_priority,
            }
            self.recorder.metadata(f"{label}_identity", identity)  # each as it answers: the log has what it can
            identities[label] = identity
        self.listeners.on_start(RunStart(identities, controller))
        self._set_state(RunState.CONNECTED)

    def _check_envelope(self, profile: Profile, params: DspParams) -> None:
        prediction, violations = envelope.check(profile, actuator_of(params), self.config.limits)
        self.recorder.metadata("envelope", {k: f"{v:.6g}" for k, v in envelope.describe(prediction).items()})
        if not violations:
            return
        text = "; ".join(v.message() for v in violations)
        if self.force_envelope and self.config.simulation:
            self._event("host", "envelope_forced", text)
            return
        self._event("host", "refused", text)
        hint = " (the simulation backend may be forced past it with --force-envelope)" if self.config.simulation else ""
        raise EnvelopeRefused(f"profile '{profile.name}' is outside the envelope: {text}{hint}")

    def _monitor(self, expected: int) -> tuple[EndCause, str]:
        d = self.devices
        timeout = self.config["run.telemetry_timeout_s"]
        budget = self.config["run.dropped_sample_budget"]
        ended_at = None
        lost_s = CLOCK.lost_s
        while True:
            deadline = CLOCK.deadline(MONITOR_PERIOD_S)
            flagged = self._flag.wait(MONITOR_PERIOD_S)
            # timeouts count the time this process ran (drivers.stalls): woken late, the bench was not running,
            # and the devices' silence meanwhile is its own; each stall goes on the timeline
            CLOCK.woke(deadline)
            if flagged:
                return self._cause
            if CLOCK.lost_s > lost_s:
                self._stalls.append(CLOCK.lost_s - lost_s)
                self._event("host", "stalled", f"the bench did not run for {CLOCK.lost_s - lost_s:.3f} s"
                            f" (timeouts do not count it; {len(self._stalls)} stall(s) in this run)")
                lost_s = CLOCK.lost_s
            now = CLOCK.now()
            ema_status = d.ema.status
            if ema_status.state == State.FAULT:
                return EndCause.DEVICE_FAULT, f"ema fault: {ema_status.fault.name.lower()}"
            if d.load.status.state == State.FAULT:
                return EndCause.DEVICE_FAULT, f"load_sim fault: {d.load.status.fault.name.lower()}"
            for label, status in (("ema", ema_status), ("load_sim", d.load.status)):
                if status.boot_counter != self._boot.get(label, status.boot_counter):
                    return EndCause.DEVICE_FAULT, (f"{label} reset under the run (boot counter"
                                                   f" {self._boot[label]} -> {status.boot_counter})")
            if d.ema.dropped_samples + d.load.dropped_samples > budget:
                return EndCause.DROPPED_SAMPLES, (f"{d.ema.dropped_samples} EMA and {d.load.dropped_samples} load"
                                                  f" samples dropped, budget {budget}")
            done = ema_status.state == State.SAFE
            if done and ema_status.stop_cause == StopCause.COMPLETE:
                ended_at = ended_at or now
                if self.ema_samples >= expected and self.load_samples >= expected:
                    return EndCause.COMPLETE, f"{expected} samples"
                if now - ended_at > timeout:  # what has not come by now was lost on the way
                    missing_ema, missing_load = expected - self.ema_samples, max(expected - self.load_samples, 0)
                    if missing_ema + missing_load > budget:
                        return EndCause.DROPPED_SAMPLES, (f"the profile ended with {missing_ema} EMA and {missing_load}"
                                                          f" load samples missing, budget {budget}")
                    return EndCause.COMPLETE, f"{expected} samples"
                continue
            if done:
                return EndCause.DEVICE_FAULT, f"ema stopped by itself: {ema_status.stop_cause.name.lower()}"
            if self.recorder.holding_back:  # the log holds the link readers back: telemetry waits, not lost
                self._last_sample = self._last_load_sample = now
            if now - self._last_sample > timeout and self._quiet(d.ema, "_last_sample", timeout):
                return EndCause.TELEMETRY_TIMEOUT, (f"no telemetry for {CLOCK.now() - self._last_sample:.3f} s"
                                                    f" (limit {timeout:g} s)")
            if (d.load.status.state == State.RUNNING and now - self._last_load_sample > timeout
                    and self._quiet(d.load, "_last_load_sample", timeout)):
                return EndCause.TELEMETRY_TIMEOUT, (f"no load_sim telemetry for"
                                                    f" {CLOCK.now() - self._last_load_sample:.3f} s (limit {timeout:g} s)")

    def _quiet(self, client, last: str, timeout: float) -> bool:
        """Still no telemetry once what is already waiting on the device's line has been read: a sample sent in time
        and left unread because this process's reader ran late (GIL, scheduling) is not the device's silence."""
        client.link.wait_for_reader(CATCH_UP_S, READER_SETTLE_S)
        CLOCK.wait_until_running(WAIT_RUNNING_MAX_S)  # a thread of ours still overdue: its stall is not counted yet
        return CLOCK.now() - getattr(self, last) > timeout

    def _finish(self, cause: EndCause, detail: str, profile: Profile, controller: str, expected: int,
                t0: float, readback: dict) -> RunResult:
        d = self.devices
        if self.state is not RunState.IDLE:  # the devices were reached: stop them, whatever happened
            self._stop_safely(cause)
        d.ema.assembler.finish()
        d.load.assembler.finish()
        received = self.ema_samples
        scope = self._collect_scope()
        self._event("host", "end", cause.value, detail)
        metrics = self._metrics(profile) if cause == EndCause.COMPLETE or received > 10 else None
        verdicts = judge(metrics, profile.limits) if metrics else []
        result = RunResult(profile, controller, cause, detail, str(self.recorder.path), metrics, verdicts,
                           received, expected, dropped(cause, expected, received, d.ema.dropped_samples),
                           time.perf_counter() - t0, readback, scope)
        self.listeners.on_end(result.as_end())
        self.recorder.metadata("result", result.as_metadata())
        if self._started:  # how often the bench itself did not run while the devices ran (drivers.stalls)
            stalls = self._stalls
            self.recorder.metadata("host_stalls", {"stalls": str(len(stalls)), "lost_s": f"{sum(stalls):.6f}",
                                                   "longest_s": f"{max(stalls, default=0.0):.6f}",
                                                   "tolerance_s": f"{CLOCK.tolerance_s:g}"})
        return result

    def _stop_safely(self, cause: EndCause) -> None:
        """ABORT on every link, then wait for each device's safe state (a device that does not get
        there leaves the run faulted)."""
        d = self.devices
        self._set_state(RunState.STOPPING, cause.value)
        for err in abort_all([d.ema, d.load], ABORT_REASON[cause]):
            self._event("host", "abort_failed", err)
        states = []
        for label, client in (("ema", d.ema), ("load_sim", d.load)):
            try:
                states.append(client.wait_for_state({State.SAFE, State.FAULT, State.IDLE}, SAFE_WAIT_S).state)
            except DriverError as err:
                self._event("host", "not_safe", f"{label}: {err}")
                states.append(None)
        self._set_state(RunState.FAULTED if State.FAULT in states or None in states else RunState.SAFE)

    def _collect_scope(self) -> dict:
        """After the devices are safe: the capture the run asked for, uploaded and recorded; {} if none."""
        session, self._scope = self._scope, None
        if session is None:
            return {}
        try:
            if session.spec is None or not self._started:
                return {}
            outcome = session.collect()
        finally:
            session.close()
        if outcome.capture is not None:
            c = self.capture = outcome.capture
            self.recorder.scope(c.describe(self._controller), c.t_s, c.signals())
            named = "+".join(schemas.logged_name(n, self._controller) for n in c.channels)
            self._event("host", "scope", f"{c.samples} samples of {named} at {c.sample_rate_hz:g} Hz,"
                                         f" trigger {c.trigger} at t = {c.trigger_t_s:.4f} s, {outcome.attempts} block"
                                         f" request(s)")
        else:
            self._event("host", "scope_failed", outcome.error)
        return outcome.as_json(self._controller)

    def _metrics(self, profile: Profile) -> Metrics | None:
        """From the samples as recorded, bench/metrics.py's definitions as bench sim computes them, streamed
        over the spool in blocks (bench/metrics_stream.py) so that the end of a long run costs no more memory
        than its middle; none from a run whose log failed (the CLI reports log_failed)."""
        if self.recorder.error is not None:
            return None
        try:
            self.recorder.sync()  # the log is well: a run whose log failed as it ended is not judged
            rows = self.spool.rows()
        except BenchError:
            return None
        model = DspParams()  # the DSP's model as read back: gear ratio and backlash for the gap metric
        gear = self.readback.get("gear_ratio", model.gear_ratio)
        alpha = self.readback.get("alpha_rad", model.alpha_rad)
        ref, rate = profile.reference, self.devices.ema.telemetry_hz
        try:
            measured = metrics_stream.of_blocks(lambda: self.spool.blocks(rows), ref.kind, ref.params, gear, alpha,
                                                rate)
        except metrics_stream.LateSamples:  # never seen: a sample 8 s late; sorted whole, as before
            data = self.spool.columns(rows)
            measured = metrics_for_signals(profile, data, gear, alpha, rate) if rows >= 2 else None
        return with_hf(measured, self.capture)
