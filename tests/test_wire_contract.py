"""The wire's contract, written once and run on both transports: python-can virtual, and serial over a pty."""

import math
import time

import pytest

from drivers import catalogue
from drivers.catalogue import AbortReason, Fault, ProfileField, State, StopCause
from drivers.device import abort_all, f32, start_all
from drivers.errors import DeviceError, DriverError, ProtocolError
from profiles.model import load as load_profile
from sim_backend.params import SimParams
from bench.upload import upload

from wire_helpers import TRANSPORTS, make_wire


@pytest.fixture(params=TRANSPORTS)
def kind(request):
    return request.param


@pytest.fixture
def wire(kind):
    w = make_wire(kind)
    w.ema.connect()
    w.load.connect()
    yield w
    w.close()


@pytest.fixture
def rt_wire(kind):
    """Devices paced to real time (aborts, watchdogs)."""
    w = make_wire(kind, realtime=True)
    w.ema.connect()
    w.load.connect()
    yield w
    w.close()


def _configure(w, profile="step", duration_s=None, **overrides):
    prof = load_profile(profile)
    if duration_s is not None:
        prof = prof.with_duration(duration_s)
    params = SimParams().with_overrides(overrides)
    return upload(w.ema, w.load, prof, params), prof


def _run(w, token=7, timeout_s=30.0):
    ema_samples, load_samples = [], []
    w.ema.add_sample_listener(ema_samples.append)
    w.load.add_sample_listener(load_samples.append)
    w.ema.arm(token)
    w.load.arm(token)
    start_all([w.ema, w.load], token)
    w.ema.wait_for_state({State.SAFE, State.FAULT}, timeout_s=timeout_s)
    if w.ema.status.state == State.SAFE:
        w.load.wait_for_state({State.SAFE, State.FAULT}, timeout_s=timeout_s)
    return ema_samples, load_samples


def test_identify(wire):
    assert wire.ema.identity.device_type.name == "EMA"
    assert wire.load.identity.device_type.name == "LOAD_SIM"
    assert wire.ema.identity.protocol == catalogue.protocol_version()
    assert wire.ema.status.state == State.IDLE and wire.ema.status.firmware_version == "1.0.0"
    assert wire.ema.telemetry_hz == 1000.0


def test_every_parameter_is_written_and_read_back_as_float32(wire):
    values = SimParams().dsp_values()
    values["watchdog_timeout_s"] = 0.3
    stored = wire.ema.write_parameters(values)
    assert stored.keys() == values.keys()
    for name, value in values.items():
        assert stored[name] == f32(value)
    assert wire.ema.read_parameters(["smc_k2", "watchdog_timeout_s"]) == {"smc_k2": 400.0, "watchdog_timeout_s": f32(0.3)}


def test_a_bad_parameter_is_refused_with_its_name(wire):
    with pytest.raises(DeviceError, match="refused write of parameter 'watchdog_timeout_s': invalid_value"):
        wire.ema.write_parameters({"watchdog_timeout_s": -1.0})
    with pytest.raises(DriverError, match="unknown EMA parameter 'no_such'"):
        wire.ema.write_parameters({"no_such": 1.0})
    with pytest.raises(DriverError, match="must be finite"):
        wire.ema.write_parameters({"smc_k1": math.nan})
    with pytest.raises(DeviceError, match="invalid_value"):
        wire.ema.write_parameters({"smc_derivatives": 7.0})  # an option code out of range


def test_profile_upload_is_acknowledged_and_checked(wire):
    _, prof = _configure(wire)
    assert wire.bench.ema.profile[ProfileField.KIND] == 0
    assert wire.bench.ema.profile[ProfileField.PARAM_0] == 1.0
    with pytest.raises(DeviceError, match="refused profile field 'controller'.*unknown_index"):
        wire.load.upload_profile({ProfileField.CONTROLLER: 0})


def test_a_whole_run_delivers_every_sample(wire):
    _configure(wire, duration_s=0.5)
    ema_samples, load_samples = _run(wire)
    time.sleep(0.1)  # the last frames may trail the final status
    assert wire.ema.status.stop_cause == StopCause.COMPLETE
    assert wire.load.status.stop_cause == StopCause.COMPLETE
    assert [s.sample_counter for s in ema_samples] == list(range(500))
    assert [s.sample_counter for s in load_samples] == list(range(500))
    assert wire.ema.dropped_samples == 0 and wire.load.dropped_samples == 0
    assert ema_samples[-1].t_s == pytest.approx(0.499)
    assert abs(ema_samples[-1].theta_s_rad - 1.0) < 0.01  # the step is reached


def test_parameters_are_refused_while_armed(wire):
    _configure(wire)
    wire.ema.arm(3)
    with pytest.raises(DeviceError, match="wrong_state"):
        wire.ema.write_parameters({"smc_k1": 1.0})
    wire.ema.disarm()
    assert wire.ema.status.state == State.IDLE


def test_an_inconsistent_configuration_is_refused_at_arm(wire):
    _configure(wire)
    wire.ema.write_parameters({"telemetry_hz": 3000.0})  # does not divide the 10 kHz current loop
    with pytest.raises(DeviceError, match="refused arm: invalid_config \\(parameter 'telemetry_hz'\\)"):
        wire.ema.arm(1)
    assert wire.ema.status.state == State.IDLE


def test_start_with_another_token_does_nothing(wire):
    _configure(wire)
    wire.ema.arm(11)
    wire.ema.start(12)
    time.sleep(0.2)
    assert wire.ema.status.state == State.ARMED


def test_abort_stops_a_running_device_in_the_safe_state(rt_wire):
    _configure(rt_wire, duration_s=5.0)
    samples = []
    rt_wire.ema.add_sample_listener(samples.append)
    rt_wire.ema.arm(5)
    rt_wire.ema.start(5)
    rt_wire.ema.wait_for_state({State.RUNNING})
    time.sleep(0.2)
    rt_wire.ema.abort(AbortReason.OPERATOR)
    status = rt_wire.ema.wait_for_state({State.SAFE})
    assert status.stop_cause == StopCause.ABORT
    time.sleep(0.1)
    n = len(samples)
    time.sleep(0.2)
    assert len(samples) == n and 100 < n < 1000  # telemetry stopped with the motion


def test_a_silent_host_trips_the_watchdog(rt_wire):
    _configure(rt_wire)
    rt_wire.ema.arm(9)
    rt_wire.ema.stop_heartbeat()
    rt_wire.load.stop_heartbeat()  # on a shared bus the load client's heartbeat reaches the EMA too
    t0 = time.monotonic()
    status = rt_wire.ema.wait_for_state({State.FAULT}, timeout_s=2.0)
    assert status.fault == Fault.WATCHDOG
    assert 0.2 <= time.monotonic() - t0 < 1.0  # watchdog_timeout_s = 0.25
    assert any(e.kind == "fault" and e.detail == "watchdog" for e in rt_wire.ema.events)
    rt_wire.ema.clear_fault()
    assert rt_wire.ema.status.fault == Fault.NONE


def test_over_travel_trips_a_latched_fault(wire):
    _configure(wire, duration_s=1.0)
    wire.ema.write_parameters({"travel_limit_rad": 0.5})
    ema_samples, _ = _run(wire)
    assert wire.ema.status.state == State.FAULT and wire.ema.status.fault == Fault.OVER_TRAVEL
    assert wire.ema.status.stop_cause == StopCause.FAULT
    with pytest.raises(DeviceError, match="refused arm: wrong_state in state fault"):
        wire.ema.arm(1)
    if wire.kind == "can":  # the EMA's own ABORT reached the load simulator on the shared bus
        assert wire.load.wait_for_state({State.SAFE}).stop_cause == StopCause.ABORT
    else:  # on its own line the load simulator waits for the host's abort
        assert wire.load.status.state == State.RUNNING
        abort_all([wire.ema, wire.load], AbortReason.DEVICE_FAULT)
        assert wire.load.wait_for_state({State.SAFE}).stop_cause == StopCause.ABORT
    assert any(e.kind == "abort" and "from ema: device_fault" in e.detail for e in wire.ema.events)
    wire.ema.clear_fault()


def test_a_protocol_mismatch_is_a_clear_error(kind):
    w = make_wire(kind)
    try:
        w.bench.ema.protocol_version = (2, 0)
        with pytest.raises(ProtocolError, match=r"speaks protocol 2\.0, but this host needs 1\.\d+"):
            w.ema.connect()
    finally:
        w.close()


def test_a_missing_device_times_out_with_advice(kind):
    w = make_wire(kind, timeout_s=0.2)
    try:
        w.bench.close()
        with pytest.raises(DriverError) as err:  # a timeout on CAN; a dead line on a pty
            w.ema.connect()
        assert "\n" not in str(err.value) and ("within 0.2 s" in str(err.value) or "cannot send" in str(err.value))
    finally:
        w.close()


def test_clients_close_twice_and_work_as_context_managers(kind):
    w = make_wire(kind)
    try:
        with w.ema as ema:
            assert ema.connected
        assert not w.ema.connected
        w.ema.close()
    finally:
        w.close()


def test_closing_a_client_of_a_running_device_stops_it(kind):
    w = make_wire(kind, realtime=True)
    try:
        w.ema.connect()
        w.load.connect()
        _configure(w, duration_s=5.0)
        w.ema.arm(4)
        w.ema.start(4)
        w.ema.wait_for_state({State.RUNNING})
        w.ema.close()
        deadline = time.monotonic() + 2.0
        while w.bench.ema.state != State.SAFE and time.monotonic() < deadline:
            time.sleep(0.01)
        assert w.bench.ema.state == State.SAFE and w.bench.ema.stop_cause == StopCause.ABORT
    finally:
        w.close()
