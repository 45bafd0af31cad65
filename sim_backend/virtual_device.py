"""What every virtual device's firmware does: the state machine, parameters, profile, commands, watchdog.

The states and their transitions are those of docs/protocol.md (section "Device state machine"):
idle -> armed (ARM with a run token) -> running (START with that token) -> stopping -> safe; a
fault is latched until CLEAR_FAULT. Parameters and the profile are accepted in idle and safe only.
Subclasses (the EMA, the load simulator) say what their parameters and profile mean and what
running is.
"""

from __future__ import annotations

import math
import threading
from typing import Any

from drivers import blockcodec, catalogue
from drivers.catalogue import (
    NO_DETAIL, AbortReason, AccessStatus, Command, CommandStatus, DeviceType, Fault, ParamOp, ProfileField, State,
    StopCause, f32,
)
from drivers.errors import TransportError
from drivers.link import Link
from drivers.stalls import CLOCK, WAIT_RUNNING_MAX_S
from drivers.transport import Frame, Transport

FIRMWARE_VERSION = (1, 0, 0)
STATUS_PERIOD_S = 0.1
WATCHDOG_POLL_S = 0.01  # armed: the housekeeping thread's check; running, the run loop checks every sample
WATCHDOG_BACKSTOP_S = 0.1  # running, and the run loop silent this much past the timeout: trip from housekeeping
CATCH_UP_S = 0.05  # a watchdog about to trip waits at most this for the frames already on its line to be read
STALL_LOOK_S = 2 * WATCHDOG_POLL_S  # ... and at least this, for the housekeeping thread to report a stall it woke from


class ConfigError(Exception):
    """A configuration the device refuses to arm with; ``index`` names the parameter (or NO_DETAIL)."""

    def __init__(self, message: str, index: int = NO_DETAIL):
        super().__init__(message)
        self.index = index


class VirtualDevice:
    NODE: int = -1
    DEVICE_TYPE: DeviceType
    PROFILE_FIELDS: frozenset[ProfileField] = frozenset()

    def __init__(self, link: Link | Transport, parameters: dict[str, float], *, serial_number: int,
                 boot_counter: int = 1, hw_revision: int = 1):
        self._owns_link = isinstance(link, Transport)
        self.link = Link(link) if isinstance(link, Transport) else link
        self.index = catalogue.parameter_table(self.NODE)
        self.names = {i: n for n, i in self.index.items()}
        missing = set(self.index) - set(parameters)
        if missing:
            raise ValueError(f"no default for parameter(s) {', '.join(sorted(missing))}")
        self.params = {n: f32(parameters[n]) for n in self.index}
        self.profile: dict[ProfileField, float] = {}
        self.serial_number = serial_number
        self.boot_counter = boot_counter
        self.hw_revision = hw_revision
        self.protocol_version = catalogue.protocol_version()  # what IDENTITY reports (tests change it)
        self.state = State.IDLE
        self.fault = Fault.NONE
        self.stop_cause = StopCause.NONE
        self.run_token: int | None = None
        self.last_heartbeat = CLOCK.now()
        self.tx_errors = 0
        self._tables = blockcodec.tables(self.link.codec)  # the catalogue's layout, for telemetry sent in blocks
        self.off_bus = False  # a planned fault (bus_off): the node neither sends nor hears
        self._lock = threading.RLock()
        self._closed = threading.Event()
        self._m = lambda suffix: catalogue.message_name(self.NODE, suffix)
        self._subscriptions = [
            (self._m("COMMAND"), self._on_command), (self._m("PARAM_WRITE"), self._on_param_write),
            (self._m("PARAM_READ"), self._on_param_read), (self._m("PROFILE_SET"), self._on_profile_set),
            ("START", self._on_start), ("ABORT", self._on_abort), ("HOST_HEARTBEAT", self._on_heartbeat),
        ]
        self._subscriptions = [(message, self._unless_off_bus(handler)) for message, handler in self._subscriptions]
        for message, handler in self._subscriptions:
            self.link.subscribe(message, handler)
        self._housekeeping = threading.Thread(target=self._keep_house, name=f"{type(self).__name__} housekeeping",
                                              daemon=True)
        self._housekeeping.start()

    # --- what subclasses provide
    def check_parameter(self, name: str, value: float) -> bool:
        """Is ``value`` acceptable for ``name`` on its own? (Consistency is checked at arm.)"""
        return math.isfinite(value)

    def check_config(self) -> None:
        """Raise ConfigError if the parameters and profile cannot be run."""

    def begin(self) -> None:
        """START accepted: start moving (called with the lock held, state already running)."""

    def halt(self) -> None:
        """Stop moving now (abort, fault, watchdog); called with the lock held."""

    # --- state
    def set_state(self, state: State, stop_cause: StopCause | None = None, fault: Fault | None = None) -> None:
        with self._lock:
            self.state = state
            if stop_cause is not None:
                self.stop_cause = stop_cause
            if fault is not None:
                self.fault = fault
            self.send_status()

    def trip(self, fault: Fault) -> None:
        """Latch a fault: stop, go to the fault state, and tell every node on the bus to abort."""
        with self._lock:
            if self.state == State.FAULT:
                return
            self.halt()
            self.set_state(State.FAULT, StopCause.FAULT, fault)
        self._send("ABORT", (self.NODE, int(AbortReason.DEVICE_FAULT)))

    def stop(self, cause: StopCause) -> None:
        """Leave armed or running for safe (through stopping)."""
        with self._lock:
            if self.state not in (State.ARMED, State.RUNNING):
                return
            self.set_state(State.STOPPING)
            self.halt()
            self.set_state(State.SAFE, cause)

    @property
    def watchdog_timeout_s(self) -> float:
        return self.params["watchdog_timeout_s"]

    def watchdog_expired(self, at: float) -> bool:
        """No host heartbeat for longer than the timeout at device time ``at`` (drivers.stalls.CLOCK: a sample's
        time on the device's clock in real time, which the run loop checks each sample against)."""
        return at - self.last_heartbeat > self.watchdog_timeout_s

    def heartbeat_lost(self, at: float | None = None) -> bool:
        """:meth:`watchdog_expired` at ``at`` (None: now), counting the frames already waiting on the device's
        line and the device's own stalls: a virtual device's process can be kept off the processor (the whole
        machine freezes at times, docs/RELIABILITY.md) and its reader thread can lose the race for the
        interpreter to the thread asking, where a DSP's receive interrupt and clock cannot; a heartbeat that
        arrived meanwhile was sent in time, and time the device did not run is not device time. Waits at most
        CATCH_UP_S for the reader to take what is waiting, and one housekeeping period, so that a stall the
        asking thread did not sleep through is seen by the housekeeping thread first."""
        if not self.watchdog_expired(CLOCK.now() if at is None else at):
            return False
        lost_s = CLOCK.lost_s
        self.link.wait_for_reader(CATCH_UP_S, STALL_LOOK_S)
        CLOCK.wait_until_running(WAIT_RUNNING_MAX_S)  # a thread of the device's overdue: its stall not counted yet
        if at is None:
            return self.watchdog_expired(CLOCK.now())
        return self.watchdog_expired(at - (CLOCK.lost_s - lost_s))  # a stall seen meanwhile was not device time

    # --- sending
    def _send(self, message: str, values) -> None:
        if self.off_bus:
            return
        try:
            self.link.send(message, values)
        except TransportError:
            self.tx_errors += 1  # a device does not crash on a full or broken bus

    def _send_values(self, ids, values) -> bool:
        """Frames ``ids`` from their signals' ``values`` (a row each), encoded and enveloped at once in compiled code
        (drivers/blockcodec.py); False, with nothing sent, if a value is one only the generated encode can say
        what is wrong with (the caller then sends frame by frame, and that encode raises as it always did)."""
        blob, offsets, bad = blockcodec.encode(self._tables, ids, values)
        if bad >= 0:
            return False
        try:
            self.link.send_blob(ids, blob, offsets)
        except TransportError:
            self.tx_errors += 1  # a device does not crash on a full or broken bus
        return True

    def send_status(self) -> None:
        self._send(self._m("STATUS"), (int(self.state), int(self.fault), *FIRMWARE_VERSION, self.boot_counter,
                                       int(self.stop_cause)))

    def _ack(self, command: int, status: CommandStatus, detail: int = 0) -> None:
        self._send(self._m("CMD_ACK"), (command, int(status), detail))

    # --- handlers (the link's reader thread)
    def _on_command(self, values: tuple, frame: Frame) -> None:
        command, arg = values
        with self._lock:
            if command == Command.IDENTIFY:
                self._ack(command, CommandStatus.OK)
                major, minor = self.protocol_version
                self._send(self._m("IDENTITY"), (int(self.DEVICE_TYPE), major, minor, self.hw_revision, self.serial_number))
                self.send_status()
            elif command == Command.STATUS:
                self._ack(command, CommandStatus.OK)
                self.send_status()
            elif command == Command.ARM:
                self._arm(command, arg)
            elif command == Command.DISARM:
                if self.state in (State.ARMED, State.SAFE, State.IDLE):
                    self._ack(command, CommandStatus.OK)
                    self.run_token = None
                    self.set_state(State.IDLE, StopCause.NONE)
                else:
                    self._ack(command, CommandStatus.WRONG_STATE)
            elif command == Command.CLEAR_FAULT:
                if self.state == State.FAULT:
                    self._ack(command, CommandStatus.OK)
                    self.set_state(State.IDLE, StopCause.NONE, Fault.NONE)
                else:
                    self._ack(command, CommandStatus.WRONG_STATE)
            else:
                self._ack(command, CommandStatus.UNKNOWN_COMMAND)

    def _arm(self, command: int, token: int) -> None:
        if self.state not in (State.IDLE, State.SAFE):
            self._ack(command, CommandStatus.WRONG_STATE)
            return
        try:
            self.check_config()
        except ConfigError as err:
            self._ack(command, CommandStatus.INVALID_CONFIG, err.index)
            return
        self._ack(command, CommandStatus.OK)
        self.run_token = token
        self.last_heartbeat = CLOCK.now()
        self.set_state(State.ARMED, StopCause.NONE)

    def _writable(self) -> bool:
        return self.state in (State.IDLE, State.SAFE)

    def _on_param_write(self, values: tuple, frame: Frame) -> None:
        index, value = values
        with self._lock:
            name = self.names.get(index)
            stored = value
            if name is None:
                status = AccessStatus.UNKNOWN_INDEX
            elif not self._writable():
                status, stored = AccessStatus.WRONG_STATE, self.params[name]
            elif not self.check_parameter(name, value):
                status, stored = AccessStatus.INVALID_VALUE, self.params[name]
            else:
                status = AccessStatus.OK
                self.params[name] = stored = f32(value)
            self._send(self._m("PARAM_VALUE"), (index, stored, int(status), int(ParamOp.WRITE)))

    def _on_param_read(self, values: tuple, frame: Frame) -> None:
        (index,) = values
        name = self.names.get(index)
        if name is None:
            self._send(self._m("PARAM_VALUE"), (index, 0.0, int(AccessStatus.UNKNOWN_INDEX), int(ParamOp.READ)))
        else:
            self._send(self._m("PARAM_VALUE"), (index, self.params[name], int(AccessStatus.OK), int(ParamOp.READ)))

    def _on_profile_set(self, values: tuple, frame: Frame) -> None:
        field, value = values
        with self._lock:
            if field not in {int(f) for f in self.PROFILE_FIELDS}:
                status, value = AccessStatus.UNKNOWN_INDEX, 0.0
            elif not self._writable():
                status = AccessStatus.WRONG_STATE
            elif not math.isfinite(value):
                status = AccessStatus.INVALID_VALUE
            else:
                status = AccessStatus.OK
                self.profile[ProfileField(field)] = value = f32(value)
            self._send(self._m("PROFILE_ACK"), (field, value, int(status)))

    def _on_start(self, values: tuple, frame: Frame) -> None:
        (token,) = values
        with self._lock:
            if self.state == State.ARMED and token == self.run_token:
                self.set_state(State.RUNNING, StopCause.NONE)
                self.begin()

    def _on_abort(self, values: tuple, frame: Frame) -> None:
        self.stop(StopCause.ABORT)

    def _unless_off_bus(self, handler):
        def receive(values: tuple, frame: Frame) -> None:
            if not self.off_bus:  # a node off the bus hears nothing
                handler(values, frame)
        return receive

    def _on_heartbeat(self, values: tuple, frame: Frame) -> None:
        self.last_heartbeat = CLOCK.now()

    def reset(self) -> None:
        """A reboot (a planned fault): stop at once, forget the run, come back idle with the boot counter + 1."""
        with self._lock:
            self.halt()
            self.run_token = None
            self.boot_counter += 1
            self.set_state(State.IDLE, StopCause.NONE, Fault.NONE)

    # --- housekeeping: periodic status, heartbeat watchdog
    def _keep_house(self) -> None:
        next_status = 0.0
        while True:
            deadline = CLOCK.deadline(WATCHDOG_POLL_S)
            closing = self._closed.wait(WATCHDOG_POLL_S)
            CLOCK.woke(deadline)  # woken late: the device was not running (its clock stops with it)
            if closing:
                return
            now = CLOCK.now()
            if (self.state == State.ARMED and self.heartbeat_lost(now)) or (
                    self.state == State.RUNNING and self.heartbeat_lost(now - WATCHDOG_BACKSTOP_S)):
                self.trip(Fault.WATCHDOG)
            if now >= next_status:
                next_status = now + STATUS_PERIOD_S
                self.send_status()

    def profile_value(self, field: ProfileField, default: float | None = None) -> float:
        if field in self.profile:
            return self.profile[field]
        if default is None:
            raise ConfigError(f"profile field '{field.name.lower()}' was never set")
        return default

    def close(self) -> None:
        """Stop moving, stop the housekeeping thread, let go of the link; twice is harmless."""
        if self._closed.is_set():
            return
        with self._lock:
            self.halt()
        self._closed.set()
        self._housekeeping.join(timeout=1.0)
        for message, handler in self._subscriptions:
            self.link.unsubscribe(message, handler)
        if self._owns_link:
            self.link.close()

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
