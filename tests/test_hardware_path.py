"""``bench run --backend hardware`` as a bench engineer runs it, against ``bench sim-device`` in another process.

The host is a separate ``python -m bench`` process reading a bench.toml, reaching the devices through
real drivers: python-can's slcan on both ends of a pseudo-terminal null modem (both devices on one
CAN bus), or one serial line per device. It holds no virtual device, exactly as on the real bench.
Every built-in profile, an abort, and a device that does not answer; each log checked, and each run's
numbers held against ``bench sim``'s.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from bench import mcaplog
from drivers.catalogue import State, StopCause
from drivers.link import default_codec
from profiles import model

from hw_helpers import WIRINGS, device_states, open_bench, run_host, subprocess_env
from log_checks import assert_run_equals_sim, motion_sent, sent_anything

RUN_S = 0.5  # long enough for every profile's metrics; the whole matrix stays a few minutes
SAMPLES = int(RUN_S * 1000)
REFUSED = "sinusoid"  # beyond the drive's voltage envelope, and the hardware backend cannot force it
PROFILES = [name for name in model.builtin_names() if name != REFUSED]
SIMULATION_MODULES = ("sim_backend.virtual_bench", "sim_backend.virtual_ema", "sim_backend.virtual_loadsim",
                      "sim_backend.virtual_device")


@pytest.fixture(scope="module", params=WIRINGS)
def rig(request):
    """``bench sim-device`` behind the wiring, for every test of this module on that wiring.

    Paced to real time, as the bench is: a 0.5 s run costs 0.5 s, and less CPU than ``--fast`` on a shared
    machine. A device whose watchdog trips (0.25 s without a heartbeat) stays latched in FAULT and refuses
    every later run on its sim-device: a failure here saying "in state fault" follows an earlier one."""
    bench = open_bench(request.param)
    yield bench
    err = bench.stop()
    bench.close()
    assert "sim-device: stopped" in err, err


@pytest.fixture
def config(rig, tmp_path):
    return rig.write_toml(tmp_path / "bench.toml")


def _run(rig, config, *args):
    return run_host(rig, "run", *args, "--config", str(config), "--json", workdir=config.parent)


def _only_log(config):
    (path,) = (config.parent / "runs").glob("*.mcap")
    return path


@pytest.mark.parametrize("name", PROFILES)
def test_every_builtin_profile_through_another_process(rig, config, name):
    host = _run(rig, config, name, "--duration", str(RUN_S))
    assert host.returncode in (0, 1), host.stderr
    out = host.json
    assert out["end_cause"] == "complete", out["detail"]
    assert out["samples"] == SAMPLES and out["dropped_samples"] == 0
    assert host.returncode == (0 if out["passed"] else 1)
    log = mcaplog.read(out["mcap"])
    assert log.complete and log.end_cause == "complete"
    assert log.counts["/ema/telemetry"] == SAMPLES and log.counts["/load_sim/telemetry"] == SAMPLES
    assert log.metadata["run"]["backend"] == "hardware"
    assert {"ema_identity", "load_sim_identity", "parameters", "result"} <= set(log.metadata)
    assert (log.metadata["ema_identity"]["device_type"], log.metadata["load_sim_identity"]["device_type"]) == (
        "ema", "load_sim")
    assert len(log.messages["/metrics"]) == 1
    assert_run_equals_sim(out, log, model.load(name).with_duration(RUN_S), out["controller"])
    held = [m for m in host.modules if m in SIMULATION_MODULES]
    assert held == [], f"the host process loaded the virtual devices: {held}"


def test_a_profile_outside_the_envelope_is_refused_before_anything_moves(rig, config):
    host = _run(rig, config, REFUSED)
    assert host.returncode == 2, host.stderr
    lines = host.stderr.strip().splitlines()
    assert len(lines) == 1 and "outside the envelope" in lines[0] and "force-envelope" not in lines[0], host.stderr
    log = mcaplog.read(_only_log(config))
    assert log.complete and log.end_cause == "refused"
    assert sent_anything(log), "the devices were reached (identified) before the refusal"
    assert motion_sent(log) == []
    states = device_states(rig, config)
    assert {s.state for s in states.values()} <= {State.IDLE, State.SAFE}, states


def test_a_soft_limit_aborts_and_leaves_the_devices_safe(rig, tmp_path):
    config = rig.write_toml(tmp_path / "bench.toml", limits={"current_a": 5.0})  # the step's i_q goes past 5 A
    host = _run(rig, config, "step", "--duration", "1.0")
    assert host.returncode == 3, host.stderr
    out = host.json
    assert out["end_cause"] == "soft_limit" and "i_q" in out["detail"], out
    log = mcaplog.read(out["mcap"], keep_raw=True)
    assert log.complete and log.end_cause == "soft_limit"
    assert log.metadata["result"]["end_cause"] == "soft_limit"
    host_states = [e.state for e in log.events() if e.source == "host" and e.kind == "state"]
    assert host_states[-2:] == ["stopping", "safe"], host_states
    abort = default_codec()["ABORT"].frame_id
    assert any(fid == abort for _, is_rx, fid, _, _ in log.frames() if not is_rx), "no ABORT on the wire"
    i_q = log.telemetry()["i_q_a"]  # within a few samples of the start: the step saturates i_q at once
    assert 0 < i_q.size < 1000 and max(abs(i_q)) > 5.0
    states = device_states(rig, config)  # asked afresh, by another host
    assert states["ema"].state == State.SAFE and states["ema"].stop_cause == StopCause.ABORT, states
    assert states["load_sim"].state == State.SAFE, states


@pytest.mark.parametrize("rig", ["serial"], indirect=True)  # what the host imports does not depend on the wiring
def test_the_host_imports_no_sim_backend_module(rig, config):
    """What the host process holds beside the drivers: no virtual device (checked on every run above) and
    no sim_backend module at all (the DSP's parameters are the drivers', drivers/dsp_params.py)."""
    host = _run(rig, config, "step", "--duration", "0.2")
    assert host.returncode in (0, 1), host.stderr
    held = [m for m in host.modules if m.split(".")[0] == "sim_backend"]
    if held and "bench.cli.sim" in host.modules:  # every command imported at start-up: issue 14 loads them lazily
        pytest.xfail(f"the CLI imports every command, and with them {held}")
    assert held == [], f"bench run imports {held} on the hardware backend"


def test_what_a_bench_run_is_made_of_imports_no_simulator():
    """The run's own modules, whatever the CLI loads beside them: the DSP's parameters are the drivers'."""
    modules = ("bench.runner", "bench.upload", "bench.devices", "bench.judge", "bench.errors", "bench.console",
               "bench.recorder", "drivers.dsp_params", "drivers.device_params")
    code = f"import sys, {', '.join(modules)}; print(sorted(m for m in sys.modules if m.startswith('sim_backend')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=subprocess_env(), timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_a_bench_run_s_parameters_are_the_dsp_s_unless_a_name_is_the_simulator_s():
    from drivers.dsp_params import DspParams
    from drivers.errors import ParameterError

    from bench.cli.run import run_parameters

    on_bench = run_parameters({"k_t_nm_per_rad": "150"}, simulation=False)
    assert type(on_bench) is DspParams and on_bench.k_t_nm_per_rad == 150.0
    fitted = run_parameters({"k_t_nm_per_rad": "150", "friction_coulomb_nm": "0.2"}, simulation=False)
    assert fitted.dsp_values() == on_bench.dsp_values()  # the simulated hardware's value is checked, not uploaded
    assert type(run_parameters({}, simulation=True)).__name__ == "SimParams"
    with pytest.raises(ParameterError, match="unknown parameter 'k_t'; valid names: .*substeps"):
        run_parameters({"k_t": "150"}, simulation=False)


@pytest.mark.parametrize("wiring", WIRINGS)
def test_a_device_that_does_not_answer_is_one_line_and_exit_2(wiring, tmp_path):
    bench = open_bench(wiring, unanswered=True)  # the cables are there, nothing behind them
    try:
        config = bench.write_toml(tmp_path / "bench.toml")
        host = run_host(bench, "run", "step", "--config", str(config), workdir=tmp_path, timeout_s=60)
    finally:
        bench.close()
    assert host.returncode == 2, host.stderr
    lines = host.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: EMA on ") and "sent no answer" in lines[0], host.stderr
    log = mcaplog.read(_only_log(config))
    assert log.complete and log.counts["/ema/telemetry"] == 0
    assert motion_sent(log) == []


def test_the_opt_in_hardware_tests_pass_against_a_rehearsal_bench(tmp_path):
    """tests/test_bench_hardware.py, which CI cannot run on a real bench, run against bench sim-device in
    real time over serial ptys, as a bench engineer rehearses them (docs/VALIDATION.md)."""
    suite = Path(__file__).with_name("test_bench_hardware.py")
    proc = subprocess.run([sys.executable, "-m", "pytest", "--hardware", "-q", "-rs", "-p", "no:cacheprovider",
                           "--basetemp", str(tmp_path / "t"), str(suite)],
                          capture_output=True, text=True, env=subprocess_env(EMA_BENCH_REHEARSE="serial"), timeout=600)
    closing = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""
    assert proc.returncode == 0 and closing.startswith("4 passed"), proc.stdout[-3000:] + proc.stderr[-2000:]
