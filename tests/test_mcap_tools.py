"""A run's MCAP file as the ecosystem sees it: Rerun converts it and decodes the telemetry into numbers."""

import json
import os
import re
import shutil
import subprocess

import pytest
from click.testing import CliRunner

from bench.cli import cli

RERUN = shutil.which("rerun")
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}


@pytest.fixture(scope="module")
def run_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    res = CliRunner().invoke(cli, ["run", "step", "--duration", "0.3", "--json", "--output-dir", str(out)],
                             env={"RERUN_ANALYTICS": "0"})
    assert res.exit_code in (0, 1), res.output  # 0.3 s is too short to settle: limits may fail, the log is whole
    out = json.loads(res.stdout)
    assert out["end_cause"] == "complete"
    return out["mcap"]


@pytest.mark.skipif(RERUN is None, reason="the rerun CLI (rerun-sdk) is not installed")
def test_rerun_converts_the_log_and_sees_numbers(run_file, tmp_path):
    rrd = tmp_path / "run.rrd"
    subprocess.run([RERUN, "mcap", "convert", run_file, "-o", str(rrd)], check=True, env=ENV, capture_output=True,
                   timeout=120)
    verify = subprocess.run([RERUN, "rrd", "verify", str(rrd)], env=ENV, capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    printed = subprocess.run([RERUN, "rrd", "print", "-vvv", str(rrd)], env=ENV, capture_output=True, text=True,
                             timeout=120).stdout
    for entity in ("/ema/telemetry", "/load_sim/telemetry", "/frames", "/events", "/metrics", "/commands"):
        assert entity in printed, entity
    # protobuf decoded into typed fields, not an opaque blob
    assert '"theta_s_rad": non-null Float64' in printed and '"sample_counter": non-null UInt64' in printed
    # the PID's two terms under frame D's names, not the generic ctrl_a, ctrl_b (bench/schemas.py)
    assert '"omega_ref_rad_s": non-null Float64' in printed and '"speed_int_a": non-null Float64' in printed
    assert '"ctrl_a"' not in printed
    # one row per telemetry sample, over the chunks the log was flushed in (plus the channel's schema row)
    rows = [int(m) for m in re.findall(r"^Chunk\(\S+\) with (\d+) rows .* - /ema/telemetry - ", printed, re.M)]
    assert sum(rows) == 300 + 1, rows
