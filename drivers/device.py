"""What the host does with any device on the wire: identify, parameters, profile, arm, start, abort, heartbeat.

:class:`DeviceClient` holds what the EMA and the load simulator share (their message sets have the
same shape, under the prefixes ``EMA_`` and ``LOAD_``); :mod:`drivers.ema` and
:mod:`drivers.loadsim` add each one's telemetry. The request and reply mechanics are
:mod:`drivers.requests`', the status and events :mod:`drivers.status`'; here is what the replies mean:
a refusal is a :class:`DeviceError` naming the device's reason, a wrong readback a :class:`ProtocolError`.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from typing import Callable

from . import catalogue
from .catalogue import (
    NO_DETAIL, AbortReason, AccessStatus, Command, CommandStatus, DeviceType, HostState, ParamOp, ProfileField, State,
    f32,
)
from .errors import DeviceError, DriverError, ProtocolError
from .link import Link
from .requests import Requests
from .status import DeviceEvent, Identity, Status, StatusWatch, decode
from .telemetry import SampleAssembler
from .transport import Transport

__all__ = ["DeviceClient", "DeviceEvent", "Identity", "Status", "abort_all", "profile_fields", "start_all"]


def _same_f32(a: float, b: float) -> bool:
    return struct.pack("<f", a) == struct.pack("<f", b)


class DeviceClient:
    NODE: int = -1
    DEVICE_TYPE: DeviceType
    LABEL = "device"

    def __init__(self, link: Link | Transport, *, timeout_s: float = 0.5, heartbeat_period_s: float = 0.05):
        self._owns_link = isinstance(link, Transport)
        self.link = Link(link) if isinstance(link, Transport) else link
        self.heartbeat_period_s = heartbeat_period_s
        self.identity: Identity | None = None
        self.parameter_index = catalogue.parameter_table(self.NODE)
        self._names_by_index = {i: n for n, i in self.parameter_index.items()}
        self._requests = Requests(self.link, self.NODE, self.LABEL, timeout_s)
        self._watch = StatusWatch(self.LABEL, self.link.name)
        self._sample_listeners: list[Callable] = []
        self._block_listeners: list[Callable | None] = []  # each sample listener's block form, or None
        self.telemetry_hz = 1000.0
        self._beating = False
        self._closed = False
        self._subscriptions: list[tuple[str, Callable]] = []
        self._subscribe(self._requests.message("STATUS"), self._watch.on_status)
        self._subscribe("ABORT", self._watch.on_abort)
        self.link.add_event_handler(self._watch.on_transport_event)

    def _subscribe(self, message: str, handler: Callable) -> None:
        """Route ``message`` to ``handler`` until close (subclasses add their telemetry)."""
        self.link.subscribe(message, handler)
        self._subscriptions.append((message, handler))

    @property
    def timeout_s(self) -> float:
        """How long a request waits for its reply, and a status wait by default."""
        return self._requests.timeout_s

    @timeout_s.setter
    def timeout_s(self, value: float) -> None:
        self._requests.timeout_s = value

    @property
    def status(self) -> Status | None:
        """The device's latest status (None before the first)."""
        return self._watch.status

    @property
    def events(self):
        """The latest 1000 :class:`DeviceEvent` values."""
        return self._watch.events

    def index_of(self, name: str) -> int:
        try:
            return self.parameter_index[name]
        except KeyError:
            raise DriverError(
                f"unknown {self.LABEL} parameter '{name}'; valid names: {', '.join(sorted(self.parameter_index))}"
            ) from None

    # --- connection
    def connect(self) -> Identity:
        """Identify the device, check its type and protocol version, start the heartbeat."""
        self._watch.forget()
        self._command(Command.IDENTIFY)
        values = self._requests.await_reply("IDENTITY", lambda v: True, "identity")
        device_type, major, minor, hw_revision, serial_number = values
        identity = Identity(decode(DeviceType, device_type), (major, minor), hw_revision, serial_number)
        if identity.device_type != self.DEVICE_TYPE:
            raise ProtocolError(
                f"expected a {self.DEVICE_TYPE.name.lower()} on {self.link.name}, but got a"
                f" {identity.device_type.name.lower()}; check the node wiring and the configuration"
            )
        ours = catalogue.protocol_version()
        if major != ours[0] or minor < ours[1]:
            raise ProtocolError(
                f"{self.LABEL} speaks protocol {major}.{minor}, but this host needs {ours[0]}.{ours[1]}"
                f" (same major, minor at least {ours[1]}); update the device firmware or the host software"
            )
        self.identity = identity
        self.wait_for_status(lambda s: True, what="its status")
        self.telemetry_hz = self.read_parameters(["telemetry_hz"])["telemetry_hz"]
        self._start_heartbeat()
        return identity

    @property
    def connected(self) -> bool:
        return self.identity is not None and not self._closed

    # --- parameters
    def write_parameters(self, values: Mapping[str, float], verify: bool = True) -> dict[str, float]:
        """Write each parameter, check the stored float32, then (``verify``) read all back and compare."""
        items = [(self.index_of(n), float(v)) for n, v in values.items()]
        for index, value in items:
            if not math.isfinite(value):
                raise DriverError(f"{self.LABEL} parameter '{self._names_by_index[index]}' must be finite, but got {value!r}")
        stored = self._exchange("PARAM_WRITE", [(i, (i, v)) for i, v in items], ParamOp.WRITE)
        for index, value in items:
            self._check_value(index, value, stored[index], "write")
        if verify:
            readback = self._exchange("PARAM_READ", [(i, (i,)) for i, _ in items], ParamOp.READ)
            for index, value in items:
                self._check_value(index, value, readback[index], "readback")
        result = {self._names_by_index[i]: stored[i] for i, _ in items}
        self._remember(result)
        return result

    def _remember(self, stored: Mapping[str, float]) -> None:
        if "telemetry_hz" in stored:
            self.telemetry_hz = stored["telemetry_hz"]

    def read_parameters(self, names: Iterable[str] | None = None) -> dict[str, float]:
        names = list(self.parameter_index) if names is None else list(names)
        indices = [self.index_of(n) for n in names]
        values = self._exchange("PARAM_READ", [(i, (i,)) for i in indices], ParamOp.READ)
        result = {self._names_by_index[i]: values[i] for i in indices}
        self._remember(result)
        return result

    def _check_value(self, index: int, wanted: float, got: float, what: str) -> None:
        if not _same_f32(wanted, got):
            raise ProtocolError(
                f"{self.LABEL} parameter '{self._names_by_index[index]}' {what}: expected {f32(wanted)!r}"
                f" (float32 of {wanted!r}), but got {got!r}"
            )

    def _exchange(self, suffix: str, requests: list[tuple[int, tuple]], op: ParamOp) -> dict[int, float]:
        """Parameter requests (index, values), pipelined; returns index -> the value the device replied."""

        def check(reply: tuple) -> None:
            index, _, status, _ = reply
            if status != AccessStatus.OK:
                name = self._names_by_index.get(index, f"#{index}")
                reason = decode(AccessStatus, status).name.lower()
                raise DeviceError(f"{self.LABEL} refused {op.name.lower()} of parameter '{name}': {reason}"
                                  f"{self._watch.state_note()}", code=reason)

        replies = self._requests.pipeline(suffix, requests, "PARAM_VALUE", key_of=lambda v: v[0],
                                          match=lambda v: v[3] == op, what=f"{suffix.lower()} reply", check=check)
        return {index: reply[1] for index, reply in replies.items()}

    # --- profile
    def upload_profile(self, fields: Mapping[ProfileField, float]) -> dict[ProfileField, float]:
        """Set each profile field and check the device's acknowledgement (value as stored, float32)."""
        stored = {}
        for field, value in fields.items():
            _, got, status = self._requests.ask("PROFILE_SET", (int(field), float(value)), "PROFILE_ACK",
                                                lambda v: v[0] == int(field), "profile acknowledgement")
            if status != AccessStatus.OK:
                reason = decode(AccessStatus, status).name.lower()
                raise DeviceError(f"{self.LABEL} refused profile field '{field.name.lower()}' = {value!r}: "
                                  f"{reason}{self._watch.state_note()}", code=reason)
            if not _same_f32(value, got):
                raise ProtocolError(f"{self.LABEL} profile field '{field.name.lower()}': expected {f32(value)!r},"
                                    f" but got {got!r}")
            stored[field] = got
        return stored

    # --- commands
    def arm(self, run_token: int) -> Status:
        self._command(Command.ARM, run_token)
        return self.wait_for_state({State.ARMED})

    def disarm(self) -> Status:
        self._command(Command.DISARM)
        return self.wait_for_state({State.IDLE})

    def clear_fault(self) -> Status:
        self._command(Command.CLEAR_FAULT)
        return self.wait_for_state({State.IDLE})

    def start(self, run_token: int) -> None:
        """Broadcast START on this client's link (both devices act on it when they share the bus)."""
        self._begin_run()
        self.link.send("START", (run_token,))

    def abort(self, reason: AbortReason = AbortReason.OPERATOR) -> None:
        """Broadcast ABORT; every armed or running device on this link goes to the safe state."""
        self.link.send("ABORT", (catalogue.NODE_HOST, int(reason)))

    def _command(self, command: Command, arg: int = 0) -> None:
        _, status, detail = self._requests.ask("COMMAND", (int(command), int(arg)), "CMD_ACK",
                                               lambda v: v[0] == int(command), f"answer to {command.name.lower()}")
        if status != CommandStatus.OK:
            reason = decode(CommandStatus, status).name.lower()
            note = ""
            if reason == "invalid_config":
                note = " (the profile)" if detail == NO_DETAIL else f" (parameter '{self._names_by_index.get(detail, detail)}')"
            raise DeviceError(f"{self.LABEL} refused {command.name.lower()}: {reason}{note}{self._watch.state_note()}",
                              code=reason)

    # --- status
    def wait_for_state(self, states: set[State], timeout_s: float | None = None) -> Status:
        return self.wait_for_status(lambda s: s.state in states, timeout_s,
                                    what="state " + " or ".join(sorted(s.name.lower() for s in states)))

    def wait_for_status(self, predicate: Callable[[Status], bool], timeout_s: float | None = None,
                        what: str = "a status") -> Status:
        return self._watch.wait(predicate, self.timeout_s if timeout_s is None else timeout_s, what)

    def add_listener(self, listener: Callable[[DeviceEvent], None]) -> None:
        self._watch.add_listener(listener)

    # --- heartbeat (one per link: clients sharing a bus share it)
    @property
    def host_state(self) -> HostState:
        return HostState(self.link.host_state)

    @host_state.setter
    def host_state(self, state: HostState) -> None:
        self.link.host_state = int(state)

    def _start_heartbeat(self) -> None:
        if not self._beating:
            self._beating = True
            self.link.acquire_heartbeat(self.heartbeat_period_s)

    def stop_heartbeat(self) -> None:
        """Stop this client's share of the heartbeat (tests use it to trip the device's watchdog)."""
        if self._beating:
            self._beating = False
            self.link.release_heartbeat()

    # --- telemetry: subclasses set ``assembler`` and call ``_deliver`` with each whole sample
    assembler: SampleAssembler

    def add_sample_listener(self, listener: Callable, block: Callable | None = None) -> None:
        """``listener(sample)`` for each whole sample; where the link brings a block of samples at once,
        ``block(columns)`` instead (field -> array, bench/listener.py's on_ema_columns), if given."""
        self._sample_listeners.append(listener)
        self._block_listeners.append(block)

    def remove_sample_listener(self, listener: Callable) -> None:
        if listener in self._sample_listeners:
            i = self._sample_listeners.index(listener)
            del self._sample_listeners[i], self._block_listeners[i]

    @property
    def dropped_samples(self) -> int:
        return self.assembler.dropped

    def _deliver(self, sample) -> None:
        for listener in self._sample_listeners:
            listener(sample)

    def _subscribe_blocks(self, parts: dict[str, int]) -> None:
        """Take the telemetry messages ``parts`` (name -> the part of a sample it is) a read's run at a time where
        the link reads blocks (Link.subscribe_block); subclasses write ``_on_frame`` and ``_emit_columns``."""
        import numpy as np

        self._parts = np.full(0x800, -1, np.int64)  # frame ID -> its part of a sample
        for name, index in parts.items():
            self._parts[self.link.codec[name].frame_id] = index
        self.link.subscribe_block(list(parts), self._on_block)

    def _on_block(self, block, values, decoded, start: int, stop: int) -> None:
        """A run of this device's telemetry frames from one read: the samples that follow on whole, at once
        (``_emit_columns(values, at, k, host ns)``); any other frame one at a time (``_on_frame(part, values,
        frame)``), as the assembler has it."""
        assembler = self.assembler
        parts = self._parts[block.ids[start:stop]]
        seq = values[start:stop, 0].astype(parts.dtype)
        whole = bool(decoded[start:stop].all())
        i = 0
        while i < stop - start:
            k = assembler.following(parts[i:], seq[i:]) if whole else 0
            if k:
                self._emit_columns(values, start + i, k, block.host_time_ns)
                i += k * assembler.n_parts
                continue
            frame_values, frame = self.link.frame_values(block, start + i)
            if frame_values is not None:
                self._on_frame(int(parts[i]), frame_values, frame)
            i += 1

    def _deliver_columns(self, columns: dict, sample_type) -> None:
        """A block of whole samples, in order: as a block to who takes one, sample by sample to the others."""
        rows = None
        for listener, block in zip(self._sample_listeners, self._block_listeners):
            if block is not None:
                block(columns)
                continue
            if rows is None:  # tolist: Python ints and floats, as a sample assembled frame by frame holds them
                rows = [sample_type(*row) for row in zip(*(columns[f].tolist() for f in sample_type._fields))]
            for sample in rows:
                listener(sample)

    def _begin_run(self) -> None:
        self.assembler.reset()

    # --- lifetime
    def close(self) -> None:
        """Stop the heartbeat, let go of the link (closing it if this client opened it); twice is harmless."""
        if self._closed:
            return
        self._closed = True
        if self.status is not None and self.status.state in (State.ARMED, State.RUNNING):
            try:  # letting go of an armed or running device: stop it first (its watchdog would, later)
                self.abort(AbortReason.HOST_ERROR)
            except (DriverError, OSError):
                pass
        self.stop_heartbeat()
        for message, handler in self._subscriptions:
            self.link.unsubscribe(message, handler)
        self._requests.close()
        if self._owns_link:
            self.link.close()

    def __enter__(self):
        if self.identity is None:
            self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def profile_fields(kind: int, params: Sequence[float], duration_s: float,
                   extra: Mapping[ProfileField, float] | None = None) -> dict[ProfileField, float]:
    """A profile upload as fields: kind, extras (the EMA's controller), duration, then the parameters."""
    if len(params) > len(catalogue.PROFILE_PARAM_FIELDS):
        raise DriverError(f"expected at most {len(catalogue.PROFILE_PARAM_FIELDS)} profile parameters, but got {len(params)}")
    fields = {ProfileField.KIND: kind, **(extra or {}), ProfileField.DURATION_S: duration_s}
    for field, value in zip(catalogue.PROFILE_PARAM_FIELDS, params):
        fields[field] = value
    return fields


def start_all(clients: Sequence[DeviceClient], run_token: int) -> None:
    """One START per distinct link: on a shared bus a single frame starts every device at once."""
    links = []
    for client in clients:
        client._begin_run()
        if client.link not in links:
            links.append(client.link)
    for link in links:
        link.send("START", (run_token,))


def abort_all(clients: Sequence[DeviceClient], reason: AbortReason) -> list[str]:
    """ABORT on every distinct link; returns the errors met (an abort must reach every link it can)."""
    errors = []
    sent = []
    for client in clients:
        if client.link in sent:
            continue
        sent.append(client.link)
        try:
            client.abort(reason)
        except (DriverError, OSError) as err:
            errors.append(f"{client.link.name}: {err}")
    return errors
