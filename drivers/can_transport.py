"""``CanTransport``: the wire protocol over any python-can interface (virtual, socketcan, slcan, pcan...).

The interface, channel, bitrate and FD mode come from configuration and are passed to ``can.Bus``
untouched, so every interface python-can supports works. Error frames and bus-state changes become
transport events. A frame with a 29-bit ID the catalogue does not define is another node's business
(a 29-bit 0x190 is not EMA_STATUS): it is counted in ``ignored_frames`` and never passed on.
"""

from __future__ import annotations

import time
from typing import Any

import can

from . import catalogue
from .errors import TransportError
from .transport import Frame, Transport

_STATE_EVENT = {can.BusState.ERROR: "bus_off", can.BusState.PASSIVE: "bus_passive", can.BusState.ACTIVE: "bus_active"}
_STATE_POLL_S = 0.1


_new_message = object.__new__


class _WireMessage(can.Message):
    """A ``can.Message`` whose copy skips re-validation.

    python-can's ``virtual`` interface deep-copies every frame for every receiver; the generic
    ``deepcopy`` of a Message costs about 15 µs here, the field copy below about 1 µs.
    """

    __slots__ = ()

    def __deepcopy__(self, memo):
        new = _new_message(_WireMessage)
        new.timestamp = self.timestamp
        new.arbitration_id = self.arbitration_id
        new.is_extended_id = self.is_extended_id
        new.is_remote_frame = self.is_remote_frame
        new.is_error_frame = self.is_error_frame
        new.channel = self.channel
        new.dlc = self.dlc
        new.data = bytearray(self.data)
        new.is_fd = self.is_fd
        new.is_rx = self.is_rx
        new.bitrate_switch = self.bitrate_switch
        new.error_state_indicator = self.error_state_indicator
        return new

    __copy__ = __deepcopy__


class CanTransport(Transport):
    """Frames on a python-can bus. ``bus`` may be given ready-made (it is then still shut down here)."""

    def __init__(
        self,
        interface: str | None = None,
        channel: Any = None,
        bitrate: int | None = None,
        fd: bool = False,
        data_bitrate: int | None = None,
        bus: can.BusABC | None = None,
        **kwargs: Any,
    ):
        super().__init__()
        self.fd = fd
        self.name = f"can {interface}:{channel}" if bus is None else f"can {type(bus).__name__}:{bus.channel_info}"
        if bus is None:
            options = dict(kwargs)
            if bitrate is not None:
                options["bitrate"] = bitrate
            if fd:
                options["fd"] = True
                if data_bitrate is not None:
                    options["data_bitrate"] = data_bitrate
            try:
                bus = can.Bus(interface=interface, channel=channel, **options)
            except (can.CanError, ValueError, OSError, ImportError) as err:
                raise TransportError(
                    f"cannot open CAN interface '{interface}' channel '{channel}': {err}; "
                    "check the interface name, the channel and that the adapter is connected"
                ) from err
        self.bus = bus
        self._state = None
        self._next_state_poll = 0.0
        self._extended_ids = catalogue.extended_ids()
        self.ignored_frames = 0  # extended-ID frames the catalogue does not define

    def _send(self, arbitration_id: int, data: bytes) -> None:
        msg = _new_message(_WireMessage)  # the fields, without Message.__init__'s checks (the codec made them)
        msg.timestamp = 0.0
        msg.arbitration_id = arbitration_id
        msg.is_extended_id = arbitration_id > 0x7FF
        msg.is_remote_frame = False
        msg.is_error_frame = False
        msg.channel = None
        msg.dlc = len(data)
        msg.data = bytearray(data)
        msg.is_fd = self.fd
        msg.is_rx = False
        msg.bitrate_switch = self.fd
        msg.error_state_indicator = False
        try:
            self.bus.send(msg)
        except can.CanError as err:
            self._report("io_error", f"send 0x{arbitration_id:X}: {err}")
            self._poll_state(force=True)
            raise TransportError(f"{self.name}: cannot send 0x{arbitration_id:X}: {err}") from err

    def _recv_internal(self, timeout: float | None) -> Frame | None:
        self._poll_state()
        try:  # in slices, so that the bus state is polled while the bus is quiet
            msg = self.bus.recv(_STATE_POLL_S if timeout is None else min(timeout, _STATE_POLL_S))
        except can.CanError as err:
            self._report("io_error", str(err))
            time.sleep(min(timeout or 0.01, 0.01))  # do not spin on a broken adapter
            return None
        if msg is None:
            return None
        if msg.is_error_frame:
            self._report("error_frame", f"id 0x{msg.arbitration_id:X} data {bytes(msg.data).hex()}")
            return None
        if msg.is_remote_frame:
            return None
        if msg.is_extended_id and msg.arbitration_id not in self._extended_ids:
            self.ignored_frames += 1
            return None
        return Frame(msg.arbitration_id, bytes(msg.data), time.time_ns(), True, int(msg.timestamp * 1e9))

    def unread(self) -> int | None:
        """Frames waiting in python-can's receive queue where the interface has one it shows (``virtual``);
        an adapter's own buffer cannot be seen from here: None."""
        queue = getattr(self.bus, "queue", None)
        return queue.qsize() if hasattr(queue, "qsize") else None

    def _poll_state(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now < self._next_state_poll:
            return
        self._next_state_poll = now + _STATE_POLL_S
        try:
            state = self.bus.state
        except (NotImplementedError, can.CanError):
            return
        if state != self._state:
            if self._state is not None or state != can.BusState.ACTIVE:
                self._report(_STATE_EVENT.get(state, "bus_active"), f"bus state {state.name}")
            self._state = state

    def _shutdown(self) -> None:
        try:
            self.bus.shutdown()
        except can.CanError as err:
            self._report("io_error", f"shutdown: {err}")
