"""Transports report trouble as events and go on; devices and clients survive random frames."""

import random
import time

import can
import pytest

from drivers.can_transport import CanTransport
from drivers.catalogue import State
from drivers.errors import DriverError, TransportError
from drivers.framing import encode_frame
from drivers.link import default_codec
from drivers.pty import open_pty
from drivers.resources import TransportSpec, open_transport
from drivers.serial_transport import SerialTransport

from wire_helpers import make_wire


class TroubledBus(can.BusABC):
    """A python-can bus that delivers an error frame, a good frame, then goes bus-off."""

    def __init__(self, **kwargs):
        super().__init__(channel="troubled", **kwargs)
        self.queue = [
            can.Message(arbitration_id=0x12, is_error_frame=True, data=b"\x01"),
            can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=False),
        ]
        self._state = can.BusState.ACTIVE

    @property
    def state(self):
        return self._state

    def _recv_internal(self, timeout):
        if self.queue:
            return self.queue.pop(0), False
        self._state = can.BusState.ERROR
        time.sleep(min(timeout or 0.0, 0.01))
        return None, False

    def send(self, msg, timeout=None):
        if self._state == can.BusState.ERROR:
            raise can.CanOperationError("bus off")

    def shutdown(self):
        super().shutdown()


class ClockedBus(TroubledBus):
    """A python-can bus whose interface stamps frames on a clock of its own (seconds since it powered up)."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.queue = [can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=False, timestamp=12.5)]


def test_a_frame_carries_the_host_s_time_and_the_interface_s_apart():
    t = CanTransport(bus=ClockedBus())
    before = time.time_ns()
    frame = t.recv(0.5)
    assert before <= frame.host_time_ns <= time.time_ns()  # epoch, whatever the adapter's clock is
    assert frame.interface_time_ns == 12_500_000_000
    t.shutdown()
    pty = open_pty()
    device, host = SerialTransport(pty), SerialTransport(pty.slave_path)
    try:
        device.send(0x110, bytes(8))
        frame = host.recv(2.0)
        assert frame.interface_time_ns == 0 and before <= frame.host_time_ns <= time.time_ns()  # a line has no clock
    finally:
        host.shutdown()
        device.shutdown()
        pty.close()


def test_error_frames_and_bus_off_are_events_not_crashes():
    t = CanTransport(bus=TroubledBus())
    events = []
    t.on_event = events.append
    frame = t.recv(0.5)
    assert frame.arbitration_id == 0x110
    assert t.recv(0.3) is None  # the bus goes quiet, and off
    assert [e.kind for e in events][:1] == ["error_frame"]
    assert "bus_off" in t.event_counts
    with pytest.raises(TransportError, match="cannot send 0x20"):
        t.send(0x20, b"\x00\x00")
    t.shutdown()
    t.shutdown()


class ScriptedBus(can.BusABC):
    """A python-can bus that delivers the given messages, then stays quiet."""

    def __init__(self, messages, **kwargs):
        super().__init__(channel="scripted", **kwargs)
        self.queue = list(messages)

    def _recv_internal(self, timeout):
        if self.queue:
            return self.queue.pop(0), False
        time.sleep(min(timeout or 0.0, 0.01))
        return None, False

    def send(self, msg, timeout=None):
        pass


def test_extended_ids_the_catalogue_does_not_define_are_ignored_and_counted():
    status = default_codec()["EMA_STATUS"]
    data = bytes(8)
    t = CanTransport(bus=ScriptedBus([
        can.Message(arbitration_id=status.frame_id, data=data, is_extended_id=True),  # a 29-bit 0x190
        can.Message(arbitration_id=0x1ABCDEF, data=data, is_extended_id=True),
        can.Message(arbitration_id=status.frame_id, data=data, is_extended_id=False),  # the real EMA_STATUS
    ]))
    try:
        frames = [t.recv(0.3), t.recv(0.2)]
        assert frames[0].arbitration_id == status.frame_id and frames[1] is None
        assert t.ignored_frames == 2 and not t.event_counts
    finally:
        t.shutdown()


def test_serial_transport_counts_garbage_and_keeps_good_frames():
    port = open_pty()
    host = SerialTransport(port.slave_path)
    try:
        good = encode_frame(0x111, bytes(range(8)))
        corrupt = bytearray(good)
        corrupt[4] ^= 0xFF
        port.write(b"\x00\x13\x37garbage\x00" + bytes(corrupt) + good + good)
        frames = [host.recv(1.0), host.recv(1.0)]
        assert [f.arbitration_id for f in frames] == [0x111, 0x111]
        assert host.crc_errors + host.framing_errors == 2
        assert sum(host.event_counts.values()) == 2
    finally:
        host.shutdown()
        port.close()


def test_open_transport_errors_are_one_line():
    with pytest.raises(TransportError, match="cannot open serial port '/dev/nope'"):
        open_transport(TransportSpec(kind="serial", port="/dev/nope"))
    with pytest.raises(TransportError, match="cannot open CAN interface 'nope'"):
        open_transport(TransportSpec(interface="nope", channel="x"))
    with pytest.raises(TransportError, match="expected transport kind one of can, serial"):
        TransportSpec(kind="usb")


def test_a_transport_spec_is_immutable_all_through():
    import dataclasses

    spec = TransportSpec(interface="pcan", channel="PCAN_USBBUS1", options={"fd": False, "auto_reset": True})
    assert spec == TransportSpec(interface="pcan", channel="PCAN_USBBUS1", options={"auto_reset": True, "fd": False})
    assert len({spec, dataclasses.replace(spec)}) == 1  # hashable: its options are not a dict behind a frozen field
    assert dict(spec.options) == {"auto_reset": True, "fd": False}
    with pytest.raises(TypeError):
        spec.options["fd"] = True  # type: ignore[index]


@pytest.mark.parametrize("kind", ["can", "serial"])
def test_random_frames_do_not_break_devices_or_clients(kind):
    w = make_wire(kind)
    try:
        w.ema.connect()
        w.load.connect()
        rng = random.Random(3)
        ids = sorted(default_codec().by_id) + [0x7FF, 0x333]
        # raw random frames straight onto the host's transports, and so onto the medium
        host_transports = {w.ema.link.transport, w.load.link.transport}
        for _ in range(1500):
            fid = rng.choice(ids)
            if fid in (0x000, 0x010, 0x211, 0x221):  # abort, start, parameter writes: valid as random frames
                continue
            data = bytes(rng.randrange(256) for _ in range(rng.choice([0, 1, 3, 5, 8, 8, 8])))
            for t in host_transports:
                t.send(fid, data)
        time.sleep(0.5)
        for device in (w.bench.ema, w.bench.load_sim):
            assert not device.link.handler_errors
        for client in (w.ema, w.load):
            assert all(issubclass(kind, DriverError) for kind in client.link.handler_errors)
        # both still answer, and still run
        assert w.ema.connect().device_type.name == "EMA"
        assert w.load.connect().device_type.name == "LOAD_SIM"
        w.ema.wait_for_status(lambda s: s.state in (State.IDLE, State.FAULT, State.SAFE, State.ARMED))
    finally:
        w.close()


def test_handler_errors_are_counted_not_kept():
    from drivers.link import Link

    link = Link(CanTransport("virtual", "handler-errors"))
    sender = CanTransport("virtual", "handler-errors")
    try:
        def broken(values, frame):
            raise ValueError("broken handler")

        link.subscribe("ABORT", broken)
        codec = link.codec["ABORT"]
        for _ in range(2000):
            sender.send(codec.frame_id, codec.encode((0, 2)))
        deadline = time.monotonic() + 10
        while link.handler_errors[ValueError] < 2000 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert link.handler_errors == {ValueError: 2000} and str(link.last_handler_error) == "broken handler"
    finally:
        sender.shutdown()
        link.close()
