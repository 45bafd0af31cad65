"""Every fault of a plan (``bench run --inject PLAN.toml``), rehearsed through the whole stack: the run
aborts naming the cause, exit 3 with one line, the devices end safe (or faulted) with no motion frame
more than 100 ms of device time after the abort, and the log is readable and says what happened."""

import json

import pytest
from click.testing import CliRunner

from bench import mcaplog
from bench.cli import cli
from drivers.catalogue import State
from run_helpers import host_states, runner_run, samples_after_abort
from sim_backend import faults

# The host's telemetry timeout above the 100 ms default: a machine loaded by other jobs must not end
# these runs before their fault does (docs/RELIABILITY.md measures such gaps at up to 220 ms).
ENV = {"RERUN_ANALYTICS": "0", "EMA_BENCH_RUN_TELEMETRY_TIMEOUT_S": "0.3"}
AT_S = 0.5

CAUSES = {  # kind: (its fields, the end causes that name it)
    "drop_telemetry": ('samples = 20', {"dropped_samples"}),
    "stall_telemetry": ('duration_s = 1.0', {"dropped_samples", "telemetry_timeout"}),
    "corrupt_serial": ('rate = 0.01', {"dropped_samples"}),
    "can_error_frames": ('count = 50', {"link_lost"}),
    "bus_off": ('', {"telemetry_timeout", "dropped_samples"}),
    "device_reset": ('device = "ema"', {"device_fault"}),
    "device_fault": ('code = "overcurrent"', {"device_fault"}),
    "torque_runaway": ('rate_nm_per_s = 2000.0', {"soft_limit", "device_fault"}),
    "serial_vanish": ('', {"link_lost"}),
    "disk_full": ('', {"log_failed"}),
}


UNREACHABLE = {"bus_off": "load_sim", "serial_vanish": "ema"}  # the fault cuts the host off that device


def _plan(tmp_path, kind, fields):
    path = tmp_path / f"{kind}.toml"
    path.write_text(f'[[fault]]\nkind = "{kind}"\nat_s = {AT_S}\n{fields}\n')
    return path


@pytest.mark.parametrize("kind", sorted(CAUSES))
def test_each_planned_fault_aborts_the_run_safe_and_names_the_cause(tmp_path, kind):
    fields, causes = CAUSES[kind]
    out = tmp_path / "runs"
    res = CliRunner().invoke(cli, ["run", "step", "--duration", "4", "--realtime", "--json", "--output-dir", str(out),
                                   "--inject", str(_plan(tmp_path, kind, fields))], env=ENV)
    assert res.exit_code == 3, res.output
    result = json.loads(res.stdout)
    assert result["end_cause"] in causes, result["detail"]
    line = res.stderr.strip()
    assert "\n" not in line and line.startswith(f"aborted: {result['end_cause']}: ")
    log = mcaplog.read(result["mcap"])
    assert log.metadata["fault_plan"]["1"].startswith(f"{kind} at {AT_S:g} s") and f"{kind}.toml" in log.attachments
    ema = log.telemetry()
    assert ema["t_s"].max() < AT_S + 1.0  # stopped soon after the fault, long before the profile's end
    if kind == "disk_full":  # nothing could be written after the disk filled: the log is read up to there
        assert not log.complete and ema["t_s"].max() < AT_S + 0.1
        return
    assert log.complete and log.end_cause == result["end_cause"]
    assert host_states(log)[-2] == "stopping" and host_states(log)[-1] in ("safe", "faulted")
    not_safe = [e.detail.split(":")[0] for e in log.events() if e.kind == "not_safe"]
    if kind in UNREACHABLE:  # the host cannot hear it say so, and says that (its watchdog stops it: below)
        assert not_safe == [UNREACHABLE[kind]] and host_states(log)[-1] == "faulted"
    else:
        assert not not_safe
    assert samples_after_abort(log) <= 100  # no motion more than 100 ms of device time after the abort


@pytest.mark.parametrize("kind", sorted(UNREACHABLE))
def test_a_device_the_host_cannot_reach_stops_by_its_watchdog(tmp_path, kind):
    plan = faults.load(_plan(tmp_path, kind, CAUSES[kind][0]))
    result, runner, states, log = runner_run(tmp_path, duration_s=4.0, faults=plan)
    cut_off = {"ema": 0, "load_sim": 1}[UNREACHABLE[kind]]
    assert states[cut_off] == State.FAULT and result.end_cause.value in CAUSES[kind][1]
    assert states[1 - cut_off] in (State.SAFE, State.FAULT)


def test_a_plan_is_refused_on_hardware(tmp_path):
    from bench.cli.run import _fault_plan
    from bench.config import load_config
    from bench.errors import BenchError

    config = load_config(None, env={}, overrides={"backend.kind": "hardware", "ema.port": "/dev/ttyUSB0"})
    with pytest.raises(BenchError, match="simulation backend only"):
        _fault_plan(str(_plan(tmp_path, "disk_full", "")), config)


@pytest.mark.parametrize("text, message", [
    ('[[fault]]\nkind = "meteor"\nat_s = 1', "expected kind one of drop_telemetry"),
    ('[[fault]]\nkind = "drop_telemetry"\nat_s = 1', "field 'samples' is required"),
    ('[[fault]]\nkind = "drop_telemetry"\nat_s = -1\nsamples = 3', "at_s: expected 0 to 1e+06, but got -1"),
    ('[[fault]]\nkind = "device_fault"\nat_s = 1\ncode = "fire"', "expected code one of watchdog"),
    ('[[fault]]\nkind = "bus_off"\nat_s = 1\nwhen = 3', "unknown field 'when'"),
    ('kind = "bus_off"', "expected only [[fault]] tables"),
    ('[[fault', "is not valid TOML"),
])
def test_a_bad_plan_is_one_line_and_exit_2(tmp_path, text, message):
    plan = tmp_path / "plan.toml"
    plan.write_text(text)
    res = CliRunner().invoke(cli, ["run", "step", "--output-dir", str(tmp_path / "runs"), "--inject", str(plan)],
                             env=ENV)
    assert res.exit_code == 2 and message in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.output
    assert not (tmp_path / "runs").exists() or not list((tmp_path / "runs").glob("*.mcap"))
