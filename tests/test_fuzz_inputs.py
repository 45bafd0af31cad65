"""A few hundred of benchmarks/fuzz_inputs.py's inputs in CI: no traceback, no hang, bad input is one line."""

import importlib.util
import sys
from pathlib import Path

from hypothesis import HealthCheck, given, settings

_spec = importlib.util.spec_from_file_location(
    "fuzz_inputs", Path(__file__).resolve().parent.parent / "benchmarks" / "fuzz_inputs.py")
fuzz = importlib.util.module_from_spec(_spec)
sys.modules["fuzz_inputs"] = fuzz  # its dataclasses look their module up by name
_spec.loader.exec_module(fuzz)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(fuzz.cases(run_share=100))
def test_fuzzed_inputs_meet_the_standard(case):
    outcome = fuzz.check(case)
    assert outcome.finding is None, f"{outcome.finding}  <- {case.describe()}"


def test_the_oracle_catches_a_traceback_and_a_multi_line_error(monkeypatch):
    from bench.cli import sim as sim_cmd

    def broken(*args, **kwargs):
        raise ZeroDivisionError("division by zero")

    monkeypatch.setattr(sim_cmd, "run_profile", broken)
    outcome = fuzz.check(fuzz.Case("sim", ["sim", "step"], {}))
    assert outcome.finding.startswith("traceback: ZeroDivisionError")

    def two_lines(*args, **kwargs):
        from bench.errors import BenchError
        raise BenchError("first\nsecond")

    monkeypatch.setattr(sim_cmd, "run_profile", two_lines)
    outcome = fuzz.check(fuzz.Case("sim", ["sim", "step"], {}))
    assert outcome.finding is None  # the CLI escapes the newline: still one line


def test_the_oracle_sees_the_new_commands_tracebacks_and_their_progress_lines(monkeypatch, tmp_path):
    from bench import paramfile

    def deep(path):
        raise RecursionError("maximum recursion depth exceeded")  # what a 5000-deep --params file gave

    monkeypatch.setattr(paramfile, "read", deep)
    case = fuzz.Case("params", ["sim", "step", "--params", "{dir}/params.toml", "--duration", "0.2"],
                     {"params.toml": b"[set]\n"})
    assert fuzz.check(case).finding.startswith("traceback: RecursionError")

    class Result:  # a long command's progress, then its one error line: bad input, met
        exception, exit_code, output = None, 2, ""
        stderr = "4/84 done · 1 failed limits · 0 errors\nerror: cannot write 'b.toml': No space left on device\n"

    assert fuzz._judge(fuzz.Case("study", [], {}), Result(), tmp_path) is None
    Result.stderr = "error: first\nerror: second\n"
    assert "not one error line" in fuzz._judge(fuzz.Case("study", [], {}), Result(), tmp_path)
