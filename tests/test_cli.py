"""`bench sim` through click's CliRunner."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from bench.cli import cli

KEYS = {
    "rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_rad", "limit_cycle_rad",
    "rms_error_rad", "max_error_rad", "gain", "phase_lag_deg", "peak_iq_a", "peak_voltage_v",
    "voltage_saturated_frac", "current_saturated_frac", "chattering_a_per_s", "hf_current_rms_a",
    "gap_crossings_per_s",
}


def run(*args):
    return CliRunner().invoke(cli, list(args))


def test_sim_json_prints_the_documented_object():
    res = run("sim", "sinusoid", "--controller", "pid", "--json")
    assert res.exit_code in (0, 1), res.output
    out = json.loads(res.stdout)
    assert set(out) == {"profile", "controller", "sim_time_s", "wall_time_s", "metrics", "limits", "passed"}
    assert out["profile"] == "sinusoid" and out["controller"] == "pid" and out["sim_time_s"] == 2.0
    assert set(out["metrics"]) == KEYS
    assert out["metrics"]["overshoot_pct"] is None  # a step metric on a sinusoid
    assert out["metrics"]["gain"] is not None
    assert res.exit_code == (0 if out["passed"] else 1)


def test_sim_step_pid_passes_and_prints_a_table():
    res = run("sim", "step", "--controller", "pid")
    assert res.exit_code == 0, res.output
    assert "PASS" in res.output and "settling_time_s" in res.output


def test_sim_duration_and_save(tmp_path):
    path = tmp_path / "run.npz"
    res = run("sim", "step", "--controller", "pid", "--duration", "0.3", "--json", "--save", str(path))
    assert json.loads(res.stdout)["sim_time_s"] == 0.3
    data = np.load(path)
    assert data["t_s"].size == 300  # the bench's 1 kHz telemetry rate by default
    assert {"omega_ref_rad_s", "speed_int_a"} <= set(data.files) and "ctrl_a" not in data.files  # frame D's names
    assert data["t_s"][1] - data["t_s"][0] == pytest.approx(1e-3)
    res = run("sim", "step", "--duration", "0.3", "--sample-rate-hz", "10000", "--save", str(path))
    assert np.load(path)["t_s"].size == 3000
    res = run("sim", "step", "--sample-rate-hz", "3000")
    assert res.exit_code == 2 and "divides current_loop_hz" in res.output


def test_set_overrides_a_parameter():
    base = json.loads(run("sim", "step", "--controller", "pid", "--json").stdout)
    slow = json.loads(run("sim", "step", "--controller", "pid", "--json", "--set", "pid_pos_kp_per_s=10").stdout)
    assert slow["metrics"]["settling_time_s"] > base["metrics"]["settling_time_s"]


@pytest.mark.parametrize(
    "args, words",
    [
        (("sim", "step", "--set", "nope=1"), ["unknown parameter 'nope'", "k_t_nm_per_rad"]),
        (("sim", "step", "--set", "k_t_nm_per_rad=stiff"), ["expects a number", "stiff"]),
        (("sim", "step", "--set", "smc_derivatives=magic"), ["model", "difference"]),
        (("sim", "step", "--set", "oops"), ["NAME=VALUE"]),
        (("sim", "no-such-profile"), ["no profile 'no-such-profile'"]),
        (("sim", "step", "--duration", "-1"), ["duration"]),
        (("sim", "step", "--save", "/no/such/dir/run.npz"), ["cannot write", "/no/such/dir/run.npz"]),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, words):
    res = run(*args)
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    for w in words:
        assert w in lines[0]
    assert "Traceback" not in res.output


def test_parameters_doc_is_in_step_with_the_code():
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    spec = importlib.util.spec_from_file_location("params_doc", root / "scripts" / "params_doc.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert (root / "docs" / "PARAMETERS.md").read_text() == mod.render(), "run: python scripts/params_doc.py > docs/PARAMETERS.md"
