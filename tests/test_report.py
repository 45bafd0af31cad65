"""Afterwards: reports plot the logged data, the backlash and bandwidth estimates are right, compare and export hold."""

import csv
import json

import can
import numpy as np
import pytest
from click.testing import CliRunner

from bench.analysis import chirp_response
from bench.cli import cli
from bench.metrics import gain_and_phase_lag
from bench.report import build_comparison, build_report
from bench.rundata import load_run
from bench.simrun import run_profile
from profiles import model
from sim_backend.params import SimParams

ENV = {"RERUN_ANALYTICS": "0"}


def bench(*args):
    return CliRunner().invoke(cli, list(args), env=ENV, catch_exceptions=False)


def _run(tmp_path_factory, *args):
    out = tmp_path_factory.mktemp("runs")
    res = bench("run", *args, "--json", "--output-dir", str(out))
    assert res.exit_code in (0, 1), res.output
    return json.loads(res.stdout)["mcap"]


@pytest.fixture(scope="module")
def step_pid(tmp_path_factory):
    return _run(tmp_path_factory, "step")


@pytest.fixture(scope="module")
def step_smc(tmp_path_factory):
    return _run(tmp_path_factory, "step", "--controller", "cnftsmc")


def test_report_plots_the_logged_data(step_pid, tmp_path):
    run = load_run(step_pid)
    rep = build_report(run)
    (line_ref, line_y) = rep.figures["tracking"].axes[0].lines[:2]
    np.testing.assert_array_equal(line_y.get_ydata(), run.ema["theta_s_rad"])
    np.testing.assert_array_equal(line_ref.get_ydata(), run.ema["theta_s_ref_rad"])
    assert line_y.get_ydata()[-1] == pytest.approx(1.0, abs=2e-3)  # the known answer: the PID settles the step
    err = rep.figures["error"].axes[0].lines[0].get_ydata()
    np.testing.assert_array_equal(err, run.ema["theta_s_ref_rad"] - run.ema["theta_s_rad"])
    res = bench("report", step_pid, "--out", str(tmp_path), "--json")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    page = open(out["html"]).read()
    assert page.count("data:image/png;base64,") == 4 and "settling_time_s" in page and "PASS" in page
    assert all(p.endswith(".png") for p in out["figures"]) and len(out["figures"]) == 4


def test_report_metrics_are_those_of_the_run(step_pid):
    run = load_run(step_pid)
    logged = run.log.messages["/metrics"][0][1]
    metrics, _ = run.metrics()
    for name, value in metrics.as_dict().items():
        if value is not None:
            assert getattr(logged, name) == pytest.approx(value, rel=1e-9), name


@pytest.mark.parametrize("alpha_rad", [0.02, 0.04])
def test_backlash_width_from_a_triangle(tmp_path_factory, alpha_rad):
    path = _run(tmp_path_factory, "triangle", "--set", f"alpha_rad={alpha_rad}")
    rep = build_report(load_run(path))
    assert rep.backlash.width_motor_rad == pytest.approx(2 * alpha_rad, rel=0.03)
    assert rep.backlash.width_flap_rad == pytest.approx(2 * alpha_rad / 30.0, rel=0.03)
    assert "backlash" in rep.figures


def test_bandwidth_from_a_chirp_matches_sine_sweeps(tmp_path_factory):
    """The known answer: fixed-frequency sinusoids through bench sim, gain fitted at each frequency."""
    params = SimParams(pid_vel_ff=0.0)  # a plain position loop, so the bandwidth falls inside the chirp
    path = _run(tmp_path_factory, "chirp", "--set", "pid_vel_ff=0")
    estimate = build_report(load_run(path)).bandwidth_hz
    chirp = model.load("chirp")
    freqs = np.arange(6.0, 13.01, 0.5)
    gains = []
    for f in freqs:
        prof = model.from_dict({"name": "sine", "duration_s": 2.0, "controller": "pid",
                                "reference": {"kind": "sinusoid", "amplitude_rad": 0.03, "frequency_hz": float(f)},
                                "load": {"kind": chirp.load.kind, **chirp.load.params}})
        d = run_profile(prof, params, "pid").result.data
        window = d["t_s"] >= 0.5
        gains.append(gain_and_phase_lag(d["t_s"][window], d["theta_s_rad"][window], d["theta_s_ref_rad"][window], f)[0])
    db = 20 * np.log10(gains)
    i = int(np.flatnonzero(db < -3)[0])
    truth = freqs[i - 1] + (-3 - db[i - 1]) * (freqs[i] - freqs[i - 1]) / (db[i] - db[i - 1])
    assert estimate == pytest.approx(truth, rel=0.1)


def test_chirp_response_on_a_known_first_order_system():
    t = np.arange(0, 20, 1e-3)
    f0, f1, sweep = 0.5, 20.0, 20.0
    ref = np.sin(2 * np.pi * (f0 * t + 0.5 * (f1 - f0) * t**2 / sweep))
    fc = 5.0  # first-order low-pass, -3 dB at 5 Hz: y' = 2 pi fc (r - y)
    y = np.zeros_like(ref)
    a = 2 * np.pi * fc * 1e-3
    for k in range(1, t.size):
        y[k] = y[k - 1] + a * (ref[k - 1] - y[k - 1])
    response = chirp_response(t, y, ref, f0, f1, sweep)
    assert response.bandwidth_hz() == pytest.approx(fc, rel=0.05)


def test_compare_deltas_are_metric_differences(step_pid, step_smc, tmp_path):
    runs = [load_run(step_pid), load_run(step_smc)]
    cmp = build_comparison(runs)
    a, b = (r.metrics()[0].as_dict() for r in runs)
    for name, values, deltas in cmp.rows():
        assert values == [a[name], b[name]]
        if a[name] is not None and b[name] is not None:
            assert deltas[1] == pytest.approx(b[name] - a[name])
    res = bench("compare", step_pid, step_smc, "--out", str(tmp_path), "--json")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["metrics"]["steady_state_error_rad"]["deltas"][1] == pytest.approx(
        b["steady_state_error_rad"] - a["steady_state_error_rad"])


@pytest.mark.parametrize("fmt,reader", [("blf", can.BLFReader), ("asc", can.ASCReader)])
def test_export_frames_round_trip_through_python_can(step_pid, tmp_path, fmt, reader):
    out = tmp_path / f"run.{fmt}"
    res = bench("export", step_pid, "--format", fmt, "-o", str(out))
    assert res.exit_code == 0, res.output
    logged = sorted(load_run(step_pid, keep_raw=True).log.frames(), key=lambda f: f[4])
    read = list(reader(str(out)))
    assert len(read) == len(logged) > 10000
    for msg, (_, is_rx, fid, data, _t) in zip(read[:2000], logged[:2000]):
        assert (msg.arbitration_id, bytes(msg.data)) == (fid, bytes(data))


def test_export_csv_holds_the_telemetry(step_pid, tmp_path):
    out = tmp_path / "run.csv"
    assert bench("export", step_pid, "--format", "csv", "-o", str(out)).exit_code == 0
    rows = list(csv.DictReader(open(out)))
    run = load_run(step_pid)
    assert len(rows) == run.ema["t_s"].size
    np.testing.assert_allclose([float(r["theta_s_rad"]) for r in rows], run.ema["theta_s_rad"])
    assert "load_torque_meas_nm" in rows[0]


def _one_line(res, *words):
    assert res.exit_code == 2, (res.exit_code, res.output)
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.output
    for word in words:
        assert word in lines[0], lines[0]


@pytest.mark.parametrize("fmt", ["csv", "blf", "asc"])
def test_export_to_a_full_disk_is_one_line(step_pid, fmt):
    # /dev/full answers every write with ENOSPC, as a full disk does
    res = CliRunner().invoke(cli, ["export", step_pid, "--format", fmt, "-o", "/dev/full"], env=ENV)
    _one_line(res, "cannot write '/dev/full'", "No space left on device", "-o")


def test_report_and_compare_to_a_place_that_cannot_be_written_are_one_line(step_pid, step_smc, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    res = CliRunner().invoke(cli, ["report", step_pid, "--out", str(blocker / "sub")], env=ENV)
    _one_line(res, "cannot write", "--out")
    res = CliRunner().invoke(cli, ["compare", step_pid, step_smc, "--out", str(blocker / "sub")], env=ENV)
    _one_line(res, "cannot write", "--out")


def test_recover_to_a_full_disk_is_one_line(step_pid):
    res = CliRunner().invoke(cli, ["recover", step_pid, "-o", "/dev/full"], env=ENV)
    _one_line(res, "No space left on device")
