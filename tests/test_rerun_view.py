"""What the live view plans and says: limits drawn, x-y scales, the verdict, the events' severity, and a
screenshot of the real viewer in which the phase plane and the backlash loop are not blank."""

import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given
from hypothesis import strategies as st

from bench.cli import cli
from bench.config import load_config
from bench.metrics import Metrics
from bench.rerun_layout import TRAJECTORY
from bench.listener import RunEnd
from bench.rerun_verdict import failures, level, verdict
from bench.rerun_view import ASPECT, changed_parameters, decade_for, plan, run_info, unit_label
from bench.judge import judge
from profiles import model
from sim_backend.params import SimParams

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}
LIMITS = load_config(None, env={}).limits


def plan_for(name: str, params: SimParams = SimParams()):
    prof = model.load(name)
    return plan(run_info(prof, prof.controller, params, LIMITS))


def test_the_step_draws_its_settling_band_overshoot_limit_and_the_travel_limit_it_moves_towards():
    p = plan_for("step")
    assert sorted(round(line.value, 9) for line in p.flap_lines) == [0.98, 1.02, 1.05, 1.2]  # no −1.2: never goes there
    assert sorted(line.value for line in p.current_lines) == [-15.0, -13.5, 13.5, 15.0]
    assert sorted(line.value for line in p.error_lines) == pytest.approx([-0.02, 0.02])
    assert [round(line.value, 6) for line in p.phase.x_lines] == [0.02, -0.02]  # the band on the phase plane too
    assert not p.has_load
    assert p.step == {"y0": 0.0, "target": 1.0, "amplitude": 1.0, "start_s": 0.0}


def test_profiles_with_a_load_get_its_panel_and_tracking_profiles_their_error_limit():
    tri = plan_for("triangle")
    assert tri.has_load and plan_for("chirp").has_load
    assert tri.flap_lines == plan_for("multistep").flap_lines == ()  # ±0.2, ±0.3 rad: the travel limits
    # (±1.2 rad) would only shrink the motion
    assert sorted(line.value for line in tri.error_lines) == [-0.01, 0.01]  # max_error_rad ≤ 0.01
    assert tri.step is None


@pytest.mark.parametrize("name", ["step", "multistep", "triangle", "chirp"])
def test_the_xy_plots_expected_extent_fills_a_panel_about_as_tall_as_planned(name):
    for xy in (plan_for(name).phase, plan_for(name).loop):
        width = (xy.x_range[1] - xy.x_range[0]) / xy.x.factor
        height = (xy.y_range[1] - xy.y_range[0]) / xy.y.factor
        assert ASPECT / math.sqrt(10) <= height / width <= ASPECT * math.sqrt(10), (name, xy)


@given(st.floats(1e-9, 1e6), st.floats(1e-9, 1e6))
def test_a_power_of_ten_brings_any_two_spans_within_a_root_ten_of_the_aspect(span_y, span_x):
    factor = decade_for(span_y, span_x)
    assert math.log10(factor) == pytest.approx(round(math.log10(factor)))
    assert ASPECT / math.sqrt(10) * 0.999 <= span_y / factor / span_x <= ASPECT * math.sqrt(10) * 1.001


def test_units_read_as_engineers_write_them():
    assert [unit_label(f, "rad") for f in (1.0, 10.0, 1e-3, 1e-2, 1e-4, 1e-6)] == \
        ["rad", "10 rad", "mrad", "10 mrad", "100 µrad", "µrad"]
    assert unit_label(10.0, "rad/s") == "10 rad/s"


def test_the_parameters_that_differ_from_the_defaults_are_named():
    changed = run_info(model.load("step"), "pid", SimParams().with_overrides({"alpha_rad": "0.03"}), LIMITS).changed
    assert changed == {"alpha_rad": (0.03, 0.02)}
    readback = {n: float(np.float32(v)) for n, v in SimParams().dsp_values().items()}  # the DSP's float32
    assert changed_parameters(readback) == {}


def step_end(metrics: Metrics, cause: str = "complete", detail: str = "2000 samples") -> RunEnd:
    verdicts = judge(metrics, model.load("step").limits)
    return RunEnd(cause, detail, metrics.as_dict(), verdicts, cause == "complete" and all(v.passed is not False for v in verdicts))


def test_a_failed_limit_is_a_fail_row_a_warning_and_a_failed_verdict():
    info = run_info(model.load("step"), "cnftsmc", SimParams(), LIMITS)
    end = step_end(Metrics(overshoot_pct=0.0, settling_time_s=math.nan, steady_state_error_rad=-0.82,
                           limit_cycle_rad=0.27, peak_iq_a=5.7))
    text = verdict(info, end)
    assert "### FAILED" in text and "| steady_state_error_rad | -0.82 | \\|x\\| <= 0.002 | **FAIL** |" in text
    assert "| settling_time_s | n/a | x <= 0.5 | n/a |" in text
    assert failures(end) == [("WARN", "limit failed: steady_state_error_rad = -0.82, expected |x| <= 0.002"),
                             ("WARN", "limit failed: limit_cycle_rad = 0.27, expected x <= 0.001"),
                             ("WARN", "run FAILED its limits")]
    aborted = step_end(Metrics(peak_iq_a=15.2), "soft_limit", "|i_q| = 15.2 A > current_a 15 at t = 0.1 s")
    assert "### ABORTED · soft_limit" in verdict(info, aborted)
    assert failures(aborted)[-1] == ("ERROR", "run ABORTED: soft_limit (|i_q| = 15.2 A > current_a 15 at t = 0.1 s)")


def test_faults_and_aborts_are_errors_or_warnings_and_a_normal_end_is_information():
    assert level("ema", "fault", "overcurrent") == "ERROR"
    assert level("ema", "state", "running -> fault") == "ERROR"
    assert level("host", "state", "faulted") == "ERROR"
    assert level("host", "end", "soft_limit (|i_q| = 15.2 A)") == "ERROR"
    assert level("host", "end", "operator (interrupted (Ctrl-C))") == "WARN"
    assert level("host", "state", "stopping (soft_limit)") == "WARN"
    assert level("ema", "abort", "from host: soft_limit") == "WARN"
    assert level("host", "refused", "peak back-EMF 270 V > 156 V") == "ERROR"
    for args in (("host", "end", "complete (2000 samples)"), ("host", "state", "stopping (complete)"),
                 ("ema", "abort", "from host: end_of_profile"), ("ema", "state", "running -> stopping (complete)")):
        assert level(*args) == "INFO", args


def rrd_texts(rrd: Path, entity: str, column: str) -> list:
    from rerun.chunk import RrdReader

    out = []
    for chunk in RrdReader(rrd).stream():
        if chunk.entity_path == entity:
            data = chunk.to_record_batch().to_pydict()
            out += [(t, value[0]) for t, value in zip(data.get("device_time", [None] * chunk.num_rows), data[column])]
    return sorted(out, key=lambda row: (row[0] is not None, row[0]))


@pytest.mark.skipif(shutil.which("rerun") is None, reason="the rerun CLI (rerun-sdk) is not installed")
def test_the_failing_cnftsmc_step_says_so_in_the_view(tmp_path):
    rrd = tmp_path / "cnftsmc.rrd"
    res = CliRunner().invoke(cli, ["run", "step", "--controller", "cnftsmc", "--unit", "serial=SN-0042", "--unit",
                                   "batch=B7", "--rerun", f"save:{rrd}", "--json", "--output-dir", str(tmp_path)],
                             env={"RERUN_ANALYTICS": "0"})
    # it fails its limits (exit 1); on a machine loaded enough to starve the telemetry it aborts (exit 3)
    assert res.exit_code in (1, 3), res.output
    documents = rrd_texts(rrd, "/verdict", "TextDocument:text")
    assert "waiting for START" in documents[0][1]
    assert any("EMA: 0x" in text and "waiting for START" in text for _, text in documents)  # once identified
    assert "unit: serial SN-0042, batch B7" in documents[-1][1]
    running = [text for _, text in documents if "### RUNNING" in text]
    assert len(running) >= 6  # one status per quarter second of the 2 s run; at the last, the verdict
    events = list(zip((lv for _, lv in rrd_texts(rrd, "/events", "TextLog:level")),
                      (tx for _, tx in rrd_texts(rrd, "/events", "TextLog:text"))))
    failed = [(lv, tx) for lv, tx in events if tx.startswith("limit failed: ")]
    assert "**FAIL**" in documents[-1][1] and failed and all(lv == "WARN" for lv, _ in failed)
    if res.exit_code == 1:
        assert "### FAILED" in documents[-1][1] and ("WARN", "run FAILED its limits") in events
    else:
        assert "### ABORTED" in documents[-1][1] and any(lv == "ERROR" and "ABORTED" in tx for lv, tx in events)


CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)


def trajectory_pixels(png: Path, box: tuple[float, float, float, float]) -> int:
    """Pixels of the trajectories' colour inside ``box`` (fractions of the width and height)."""
    from PIL import Image

    image = np.asarray(Image.open(png).convert("RGB")).astype(int)
    h, w, _ = image.shape
    x0, y0, x1, y1 = box
    region = image[int(y0 * h):int(y1 * h), int(x0 * w):int(x1 * w)]
    return int(np.count_nonzero(np.all(np.abs(region - np.array(TRAJECTORY)) < 40, axis=-1)))


@pytest.mark.skipif(CHROMIUM is None or shutil.which("rerun") is None,
                    reason="chromium (apt-get install chromium) or the rerun CLI is not installed")
def test_a_screenshot_of_the_viewer_shows_the_phase_plane_and_the_backlash_loop(tmp_path):
    rrd = tmp_path / "step.rrd"
    res = CliRunner().invoke(cli, ["run", "step", "--duration", "1", "--rerun", f"save:{rrd}", "--json",
                                   "--output-dir", str(tmp_path)], env={"RERUN_ANALYTICS": "0"})
    assert res.exit_code in (0, 1), res.output
    shot = subprocess.run([sys.executable, str(ROOT / "scripts" / "view_screenshot.py"), str(rrd), "--out-dir",
                           str(tmp_path), "--size", "1600x1000"], env=ENV, capture_output=True, text=True, timeout=300)
    assert shot.returncode == 0, shot.stderr
    png = Path(shot.stdout.split()[-1])
    # the middle column (columns 4 : 3 : 3), its top half the phase plane, its bottom half the loop
    phase, loop = (0.42, 0.08, 0.68, 0.45), (0.42, 0.55, 0.68, 0.93)
    assert trajectory_pixels(png, phase) > 300
    assert trajectory_pixels(png, loop) > 300
    assert trajectory_pixels(png, (0.0, 0.08, 0.38, 0.93)) < 50  # the colour is the trajectories' alone
