"""The issue's table of bad input, through the CLI: one line on stderr, exit 2, nothing moved, no traceback."""

import json

import pytest
from click.testing import CliRunner

from bench.cli import cli

ENV = {"RERUN_ANALYTICS": "0"}
SINE = """name = "s"
duration_s = 0.5
[reference]
kind = "sinusoid"
amplitude_rad = {amplitude}
frequency_hz = 2.0
[limits]
gain = {{ min = 0.9, max = 1.1 }}
"""


def bench(*args, env=None):
    return CliRunner().invoke(cli, list(args), env={**ENV, **(env or {})})


def one_line_exit_2(res, *words):
    assert res.exit_code == 2, (res.exit_code, res.output, res.exception)
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.output
    for word in words:
        assert word in lines[0], lines[0]


@pytest.mark.parametrize("args, words", [
    (["--sample-rate-hz", "0"], ["sample rate", "but got 0"]),
    (["--sample-rate-hz", "nan"], ["sample rate", "but got nan"]),
    (["--sample-rate-hz", "3"], ["sample rate"]),
    (["--duration", "1e9"], ["duration must be in [0.01, 86400] s"]),
    (["--duration", "1e-9"], ["duration must be in"]),
    (["--duration", "nan"], ["duration must be in"]),
    (["--duration", "7000"], ["GB of logged samples", "lower --duration or --sample-rate-hz"]),
    (["--set", "pid_pos_kp_per_s=1e39"], ["'pid_pos_kp_per_s' must be in"]),
    (["--set", "gear_ratio=1e30"], ["'gear_ratio' must be in [1, 1000]"]),
    (["--set", "substeps=1e9"], ["'substeps' must be a whole number in [1, 100]"]),
    (["--set", "current_loop_hz=1e9"], ["'current_loop_hz' must be in"]),
    (["--set", "noise_seed=-1"], ["'noise_seed'"]),
])
def test_bench_sim_refuses_with_one_line(args, words):
    one_line_exit_2(bench("sim", "step", *args), *words)


@pytest.mark.parametrize("args, words", [
    (["--duration", "1e9"], ["duration must be in"]),
    (["--duration", "1e-9"], ["duration must be in"]),
    (["--rerun", "serve:99999"], ["port in 1..65535", "99999"]),
    (["--rerun", "serve:-1"], ["port in 1..65535"]),
    (["--set", "pid_pos_kp_per_s=1e39"], ["'pid_pos_kp_per_s' must be in"]),
    (["--set", "gear_ratio=1e30"], ["'gear_ratio' must be in"]),
])
def test_bench_run_refuses_before_anything_is_opened(tmp_path, args, words):
    one_line_exit_2(bench("run", "step", *args, "--output-dir", str(tmp_path)), *words)
    assert not list(tmp_path.iterdir()), "nothing was started, so no log was written"


@pytest.mark.parametrize("content, words", [
    (b'name = "\xff"\nduration_s = 1.0\n', ["not UTF-8 text (byte 0xFF at offset 8)"]),
    (b"x = " + b"[" * 1000 + b"]" * 1000 + b"\n", ["nested too deeply"]),
    (b'name = "a\\u0000b"\nduration_s = 1.0\n', ["holds a control character"]),
    (b'name = "x/../../../../../ESCAPED"\nduration_s = 1.0\n[reference]\nkind = "step"\namplitude_rad = 0.1\n',
     ["key 'name' may hold only"]),
])
@pytest.mark.parametrize("command", [["sim"], ["run"], ["profiles", "check"]])
def test_bad_profile_files_are_one_line(tmp_path, content, words, command):
    path = tmp_path / "p.toml"
    path.write_bytes(content)
    out = tmp_path / "runs"
    extra = ["--output-dir", str(out)] if command == ["run"] else []
    one_line_exit_2(bench(*command, str(path), *extra), *words)
    assert not out.exists()


def test_profiles_show_of_a_non_utf8_file_is_one_line(tmp_path):
    path = tmp_path / "p.toml"
    path.write_bytes(b'name = "\xff"\n')
    one_line_exit_2(bench("profiles", "show", str(path)), "not UTF-8 text (byte 0xFF at offset 8)")


def test_a_non_utf8_bench_toml_is_one_line(tmp_path):
    cfg = tmp_path / "bench.toml"
    cfg.write_bytes(b'[run]\noperator = "\xe9"\n')
    one_line_exit_2(bench("config", "show", "--config", str(cfg)), "not UTF-8 text")


@pytest.mark.parametrize("value", ["nan", "inf", "-1", "1e9"])
def test_bench_toml_values_outside_their_range_are_one_line(tmp_path, value):
    one_line_exit_2(bench("config", "show", env={"EMA_BENCH_LIMITS_TRAVEL_RAD": value}), "'limits.travel_rad' must be in")


@pytest.mark.parametrize("amplitude", ["0.0", "-0.0"])
def test_a_sinusoid_of_amplitude_zero_has_no_gain_rather_than_a_crash(tmp_path, amplitude):
    path = tmp_path / "p.toml"
    path.write_text(SINE.format(amplitude=amplitude))
    res = bench("sim", str(path), "--json")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["metrics"]["gain"] is None and out["metrics"]["phase_lag_deg"] is None
    assert out["limits"]["gain"]["passed"] is None


def test_a_step_of_amplitude_zero_is_a_hold(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text('name = "hold"\nduration_s = 0.5\n[reference]\nkind = "step"\namplitude_rad = 0.0\n')
    res = bench("sim", str(path), "--json")
    assert res.exit_code == 0, res.output
    metrics = json.loads(res.stdout)["metrics"]
    assert metrics["rise_time_s"] is None and metrics["steady_state_error_rad"] is not None


def test_a_simulation_that_would_log_under_two_samples_is_refused():
    one_line_exit_2(bench("sim", "step", "--duration", "0.01", "--sample-rate-hz", "100"), "at least 2")


# --- the commands added last session: their files, options and output places (found by an adversary's pass)

NESTED = b"x = " + b"[" * 5000 + b"]" * 5000 + b"\n"
HUGE = b"# " + b"x" * (2 << 20) + b"\n"


@pytest.mark.parametrize("content, words", [
    (NESTED, ["nested too deeply"]),  # was a RecursionError traceback
    (b"x = " + b"{a = " * 3000 + b"1" + b"}" * 3000 + b"\n", ["nested too deeply"]),
    (HUGE, ["larger than 1024 KiB"]),
    (b"\xff\xfe[set]\n", ["not UTF-8 text (byte 0xFF at offset 0)"]),
])
@pytest.mark.parametrize("option", ["--params", "--inject"])
def test_bad_parameter_files_and_fault_plans_are_one_line_before_anything_is_opened(tmp_path, content, words, option):
    path = tmp_path / "f.toml"
    path.write_bytes(content)
    out = tmp_path / "runs"
    one_line_exit_2(bench("run", "step", option, str(path), "--duration", "0.2", "--output-dir", str(out)), *words)
    assert not out.exists()
    if option == "--params":
        one_line_exit_2(bench("sim", "step", option, str(path)), *words)


def test_a_plan_with_a_bad_rig_value_is_refused_before_its_first_step(tmp_path):
    out = tmp_path / "plans"
    one_line_exit_2(bench("plan", "quick", "--unit", "u1", "--rig", "gear_ratio=nan", "--output-dir", str(out)),
                    "'gear_ratio' must be finite")  # was exit 1, each step refused in turn
    assert not out.exists()


@pytest.mark.parametrize("args, words", [
    (["--tolerance", "nan"], ["--tolerance in [0, 100]", "nan"]),  # flagged nothing, silently
    (["--tolerance", "-1"], ["--tolerance in [0, 100]"]),
    (["--tolerance", "inf"], ["--tolerance in [0, 100]"]),
    (["--plot", ""], ["--plot", "empty"]),  # was ignored
    (["--since", ""], ["--since", "empty"]),
])
def test_history_options_that_would_judge_nothing_are_refused(tmp_path, args, words):
    one_line_exit_2(bench("history", "--dir", str(tmp_path), *args), *words)


def test_tune_refuses_an_unwritable_best_file_before_it_searches_and_a_bad_storage_url(tmp_path):
    table = tmp_path / "trials.parquet"
    one_line_exit_2(bench("tune", "studies/tune_pid.toml", "--out", str(table), "--workers", "0",
                          "--best", str(tmp_path / "no-such-folder" / "best.toml")), "cannot write", "--best")
    one_line_exit_2(bench("tune", "studies/tune_pid.toml", "--out", str(table), "--workers", "0",
                          "--storage", "nope://"), "cannot open the Optuna storage 'nope://'")  # was a traceback
    assert not list(tmp_path.iterdir()), "nothing was searched, so no table was written"


def test_dbc_c_source_into_a_file_or_over_damaged_files_is_one_line(tmp_path):
    one_line_exit_2(bench("dbc", "c-source", "/dev/full"), "'/dev/full' is not a folder")
    one_line_exit_2(bench("dbc", "c-source", "/dev/full", "--check"), "is not a folder")
    assert bench("dbc", "c-source", str(tmp_path)).exit_code == 0
    (tmp_path / "ema_bench.h").write_bytes(b"\xff\xfe")  # was a UnicodeDecodeError
    res = bench("dbc", "c-source", str(tmp_path), "--check")
    assert res.exit_code == 1 and "out of date" in res.output and "ema_bench.h" in res.output, res.output


def test_outputs_written_after_long_work_are_whole_or_absent(tmp_path, monkeypatch):
    import os

    from bench import outfiles
    from bench.errors import BenchError

    target = tmp_path / "best.toml"

    def full(src, dst):  # the last step of the write fails, as the disk filling under it would
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(BenchError, match="cannot write '.*best.toml': No space left on device; give a writable place with --best"):
        outfiles.write_text(target, "x = 1\n" * 1000, "--best")
    monkeypatch.undo()
    assert list(tmp_path.iterdir()) == [], "no truncated file, no scratch file"
    outfiles.write_text(target, "x = 1\n", "--best")
    assert target.read_text() == "x = 1\n"


def test_validate_with_an_option_among_its_plant_values_writes_its_page(tmp_path):
    res = bench("run", "step", "--duration", "0.5", "--fast", "--output-dir", str(tmp_path / "runs"), "--json")
    assert res.exit_code in (0, 1, 3), res.output
    log = json.loads(res.stdout)["mcap"]
    res = bench("validate", log, "--set", "smc_virtual_control=paper", "--out", str(tmp_path / "v"), "--json")
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception  # was a ValueError ('g' of a str)
    assert res.exit_code == 0, res.output
    assert "smc_virtual_control = paper" in open(json.loads(res.stdout)["html"]).read()
