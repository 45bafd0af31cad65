"""`bench report` and `compare` stream: the metrics and figures of a run summarised in two passes over
its log (bench/runsummary.py) are those of the run read whole (bench/rundata.py), on real logs of
every reference kind, with and without a load, in blocks small enough that every window, crossing
and envelope bucket straddles block boundaries."""

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from bench import ordered, plotdata
from bench.cli import cli
from bench.figures import envelope
from bench.ordered import Ordered
from bench.rundata import load_run
from bench.runsummary import summarize

ENV = {"RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg"}
RUN_ENV = {**ENV, "EMA_BENCH_RUN_TELEMETRY_TIMEOUT_S": "2.0"}  # a loaded machine must not cut the runs short
# sums, means and the sine fits add in another order than numpy's whole-array calls: within rounding
SUMMED = {"chattering_a_per_s", "steady_state_error_rad", "rms_error_rad", "gain", "phase_lag_deg"}
RUNS = {  # the built-in profiles (a load: triangle's damper, chirp's spring, multistep's constant torque)
    "step": ("step", "--duration", "3"),
    "sinusoid": ("sinusoid", "--force-envelope", "--duration", "3"),
    "multistep": ("multistep", "--duration", "4"),
    "triangle": ("triangle",),
    "chirp": ("chirp",),
}


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    out = {}
    for name, args in RUNS.items():
        folder = tmp_path_factory.mktemp(name)
        res = CliRunner().invoke(cli, ["run", *args, "--fast", "--json", "--output-dir", str(folder)], env=RUN_ENV)
        assert res.exit_code in (0, 1), res.output
        out[name] = json.loads(res.stdout)["mcap"]
    return out


@pytest.fixture
def small_blocks(monkeypatch):
    """Blocks of a few dozen rows and envelopes past 300 points: the streaming paths, on short runs."""
    monkeypatch.setattr(ordered, "HOLD", 13)
    monkeypatch.setattr(ordered, "BLOCK", 37)
    monkeypatch.setattr(plotdata, "MAX_LINE_POINTS", 300)


@pytest.mark.parametrize("kind", list(RUNS))
def test_streamed_metrics_are_those_of_the_whole_run(logs, kind, small_blocks):
    whole, streamed = load_run(logs[kind]), summarize(logs[kind])
    assert streamed.samples == whole.samples and streamed.late_samples == 0
    a, b = whole.metrics()[0].as_dict(), streamed.metrics()[0].as_dict()
    assert a.keys() == b.keys()
    for name in a:
        if name in SUMMED and a[name] is not None:
            assert b[name] == pytest.approx(a[name], rel=1e-9, abs=1e-12), name
        else:
            assert b[name] == a[name], (name, a[name], b[name])  # exact
    assert [v.passed for v in whole.metrics()[1]] == [v.passed for v in streamed.metrics()[1]]


@pytest.mark.parametrize("kind", ["step", "chirp"])
def test_streamed_figures_draw_the_whole_runs_envelopes(logs, kind, small_blocks):
    whole, streamed = load_run(logs[kind]), summarize(logs[kind])
    e = whole.ema
    series = {"theta_s_rad": e["theta_s_rad"], "theta_s_ref_rad": e["theta_s_ref_rad"], "i_q_a": e["i_q_a"],
              "error_rad": e["theta_s_ref_rad"] - e["theta_s_rad"], "i_d_a": e["i_d_a"]}
    for name, y in series.items():
        x_want, y_want = envelope(e["t_s"], y, max_points=300)
        x_got, y_got = streamed.plots.trace(name)
        np.testing.assert_array_equal(x_got, x_want, err_msg=name)
        np.testing.assert_array_equal(y_got, y_want, err_msg=name)
    grid = streamed.plots.phase.grid  # a long phase plane: the cells its line passes through
    err = series["error_rad"]
    rate = np.gradient(err, e["t_s"])
    x0, x1, y0, y1 = streamed.plots.phase.extent
    assert x0 == err.min() and x1 == err.max() and y0 == pytest.approx(rate.min()) and y1 == pytest.approx(rate.max())
    cx = np.rint((err - x0) / (x1 - x0) * (grid.shape[1] - 1)).astype(int)
    cy = np.rint((rate - y0) / (y1 - y0) * (grid.shape[0] - 1)).astype(int)
    assert grid[np.clip(cy, 0, grid.shape[0] - 1), np.clip(cx, 0, grid.shape[1] - 1)].all(), "every sample's cell"


def test_a_short_runs_phase_plane_is_its_curve_exactly(logs, monkeypatch):
    monkeypatch.setattr(ordered, "HOLD", 5)
    monkeypatch.setattr(ordered, "BLOCK", 11)
    whole, streamed = load_run(logs["step"]), summarize(logs["step"])
    err = whole.ema["theta_s_ref_rad"] - whole.ema["theta_s_rad"]
    x, y = streamed.plots.phase.points()
    np.testing.assert_array_equal(x, err)
    np.testing.assert_array_equal(y, np.gradient(err, whole.ema["t_s"]))  # numpy's own formulas, block by block


def test_blocks_come_out_in_counter_order_and_a_sample_too_late_is_counted():
    got = []
    stream = Ordered(lambda b: got.append(b["sample_counter"].copy()), hold=4, block=6)
    counters = list(range(40))
    counters[10], counters[12] = counters[12], counters[10]  # out of turn within the hold: put back
    counters.insert(35, 3)  # 32 rows late: passed on where it came, and counted
    for a in range(0, len(counters), 5):
        part = np.array(counters[a:a + 5])
        stream.add({"sample_counter": part, "t_s": part * 1e-3})
    stream.finish()
    out = np.concatenate(got)
    assert stream.late == 1 and out.size == 41 and stream.rows == 41
    np.testing.assert_array_equal(np.delete(out, np.flatnonzero(out == 3)[1]), np.arange(40))


def test_the_median_interval_is_numpys():
    from bench.metrics_stream import Survey

    rng = np.random.default_rng(3)
    for n in (2, 3, 10, 11, 1001):
        t = np.cumsum(rng.choice([1e-3, 1.0000001e-3, 2e-3, 0.999e-3], size=n))
        s = Survey()
        for a in range(0, n, 7):
            s.add({"t_s": t[a:a + 7]})
        assert s.median_interval_s == np.median(np.diff(t)) and s.n == n
        assert s.t_first == t[0] and s.t_last == t[-1]
    assert math.isnan(Survey().median_interval_s)


def _signals(kind: str, n: int = 700, dt: float = 1e-3) -> dict:
    """Synthetic telemetry with a step response's crossings and settling, noise and saturation flags."""
    rng = np.random.default_rng(7)
    t = np.arange(n) * dt
    y = 1.0 - np.exp(-t / 0.05) * np.cos(40 * t) + rng.normal(scale=0.004, size=n)
    ref = np.ones(n) if kind == "step" else np.sin(2 * np.pi * 5 * t)
    return {"t_s": t, "theta_s_rad": y, "theta_s_ref_rad": ref, "i_q_a": rng.normal(size=n),
            "i_q_ref_a": rng.normal(size=n), "i_d_a": rng.normal(size=n), "u_d_v": rng.normal(size=n),
            "u_q_v": rng.normal(size=n), "theta_rad": 30 * y + rng.normal(scale=0.05, size=n),
            "voltage_saturated": (rng.random(n) > 0.9).astype(float), "current_saturated": (rng.random(n) > 0.8) * 1.0}


@pytest.mark.parametrize("kind,params", [("step", {"amplitude_rad": 1.0}), ("sinusoid", {"frequency_hz": 5.0}),
                                         ("multistep", {})])
@pytest.mark.parametrize("block", [1, 2, 3, 37, 700])
def test_every_block_boundary_gives_the_metrics_of_compute(kind, params, block):
    from bench.metrics import compute
    from bench.metrics_stream import MetricsStream, Survey

    sig = _signals(kind)
    want = compute(sig, kind, params, 30.0, 0.02, 1000.0).as_dict()
    blocks = [{k: v[a:a + block] for k, v in sig.items()} for a in range(0, sig["t_s"].size, block)]
    survey = Survey()
    for b in blocks:
        survey.add(b)
    stream = MetricsStream(survey, kind, params, 30.0, 0.02)
    for b in blocks:
        stream.add(b)
    got = stream.result().as_dict()
    for name in want:
        if name in SUMMED and want[name] is not None:
            assert got[name] == pytest.approx(want[name], rel=1e-9, abs=1e-12), name
        else:
            assert got[name] == want[name], (name, want[name], got[name])


@pytest.mark.parametrize("block", [1, 2, 3, 37])
def test_every_block_boundary_gives_the_envelope_and_the_gradient(block):
    sig = _signals("step", 5000)
    t, y = sig["t_s"], np.round(sig["theta_s_rad"], 2)  # ties in every bucket: the earlier sample wins, as argmin's
    env, rate = plotdata.Envelope(t.size, max_points=300), plotdata.Gradient(uniform=False)
    rates = []
    for a in range(0, t.size, block):
        env.add(t[a:a + block], y[a:a + block])
        rates.append(rate.add(t[a:a + block], y[a:a + block]))
    rates.append(rate.finish())
    for got, want in zip(env.points(), envelope(t, y, max_points=300)):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(np.concatenate(rates), np.gradient(y, t))


@pytest.mark.parametrize("kind", ["triangle", "step"])
def test_the_streamed_csv_is_the_whole_runs_rows(logs, kind, tmp_path, monkeypatch):
    import csv

    from bench import csvexport

    monkeypatch.setattr(csvexport, "HOLD", 5)
    monkeypatch.setattr(csvexport, "BLOCK", 17)
    monkeypatch.setattr(csvexport, "CSV_ROWS", 29)
    out = tmp_path / "run.csv"
    res = CliRunner().invoke(cli, ["export", logs[kind], "--format", "csv", "-o", str(out)], env=ENV)
    assert res.exit_code == 0 and "late" not in res.output, res.output
    run = load_run(logs[kind])
    ema, load = run.ema, run.load
    rows = list(csv.reader(open(out)))
    names = [n for n in load if n not in ("sample_counter", "t_s")]
    from bench import mcaplog, schemas

    controller = mcaplog.read(logs[kind], topics=set(), until_data=True).metadata["run"]["controller"]
    header = [schemas.logged_name(n, controller) for n in ema]  # the controller's terms as frame D names them
    assert rows[0] == header + [f"load_{n}" for n in names] and len(rows) == ema["t_s"].size + 1
    by_counter = {int(c): i for i, c in enumerate(load["sample_counter"])}  # the last one logged wins
    for k in range(0, ema["t_s"].size, 97):
        row = rows[k + 1]
        assert row[:len(ema)] == [str(ema[n][k].item()) for n in ema]
        j = by_counter.get(int(ema["sample_counter"][k]))
        assert row[len(ema):] == ([str(load[n][j].item()) for n in names] if j is not None else [""] * len(names))


def test_a_streamed_chirps_response_is_the_sine_fits_of_its_windows(logs, small_blocks):
    from bench.metrics import fit_sine

    whole, streamed = load_run(logs["chirp"]), summarize(logs["chirp"])
    e, p = whole.ema, whole.profile.reference.params
    t, y, ref = e["t_s"], e["theta_s_rad"], e["theta_s_ref_rad"]
    sweep = min(p["sweep_s"], whole.profile.duration_s)
    want = []  # the windows' fits as lstsq finds them on the whole series
    for f in np.geomspace(max(p["f0_hz"], 1e-3), p["f1_hz"], 40):
        tc, half = (f - p["f0_hz"]) / (p["f1_hz"] - p["f0_hz"]) * sweep, 2.0 / f
        w = (t >= tc - half) & (t <= tc + half)
        if w.sum() < 16 or tc - half < t[0] or tc + half > t[-1]:
            continue
        fy, fr = fit_sine(t[w] - tc, y[w], f), fit_sine(t[w] - tc, ref[w], f)
        want.append((f, fy.amplitude / fr.amplitude, (np.degrees(fy.phase_rad - fr.phase_rad) + 180) % 360 - 180))
    got = streamed.response
    assert len(want) > 20 and got.frequency_hz.size == len(want) and streamed.ema == {}
    np.testing.assert_allclose(got.frequency_hz, [w[0] for w in want], rtol=0)
    np.testing.assert_allclose(got.gain, [w[1] for w in want], rtol=1e-9)
    np.testing.assert_allclose(got.phase_deg, [w[2] for w in want], rtol=0, atol=1e-7)


@pytest.mark.parametrize("whole", [True, False])
def test_the_high_frequency_rms_is_hf_rms_whole_or_its_windows_mean_square(whole, monkeypatch):
    from bench import metrics_stream
    from bench.metrics import compute, hf_rms
    from bench.metrics_stream import MetricsStream, Survey

    sig = _signals("multistep", 1000, dt=2.5e-4)  # 4 kHz: the band above 500 Hz is seen
    if not whole:
        monkeypatch.setattr(metrics_stream, "HF_WHOLE_SAMPLES", 300)
    survey, blocks = Survey(), [{k: v[a:a + 37] for k, v in sig.items()} for a in range(0, 1000, 37)]
    for b in blocks:
        survey.add(b)
    stream = MetricsStream(survey, "multistep", {}, 30.0, 0.02)
    for b in blocks:
        stream.add(b)
    got = stream.result().hf_current_rms_a
    if whole:
        assert got == compute(sig, "multistep", {}, 30.0, 0.02, survey.sample_rate_hz).hf_current_rms_a
    else:
        parts = [sig["i_q_a"][a:a + 300] for a in range(0, 1000, 300)]
        values = [hf_rms(p, survey.sample_rate_hz) for p in parts]
        assert got == pytest.approx(math.sqrt(sum(v * v * p.size for v, p in zip(values, parts)) / 1000), rel=1e-12)


def test_a_1_khz_rate_a_few_ulps_off_sees_no_band_above_500_hz():
    from bench.metrics import sees_band

    t = (np.arange(1_000_000) + 123_456_789) * 1e-3  # times of a log lengthened far: intervals a few ulps off
    rate = 1.0 / np.median(np.diff(t))
    assert rate != 1000.0 and not sees_band(rate) and not sees_band(1000.0)
    assert sees_band(2000.0) and sees_band(1000.0 * (1 + 1e-6))


def test_a_long_backlash_loop_is_drawn_from_the_cells_it_passes(logs, monkeypatch):
    from bench.plotdata import trail_of
    from bench.report import build_report

    run = summarize(logs["triangle"])
    x, y = run.ema["theta_s_rad"], run.ema["theta_rad"] / run.gear_ratio - run.ema["theta_s_rad"]
    assert trail_of(x, y).whole  # a short loop: its line, as before
    monkeypatch.setattr(plotdata, "MAX_LINE_POINTS", 300)
    trail = trail_of(x, y)
    assert not trail.whole and trail.grid.any() and trail.points()[0].size == 0
    ax = build_report(run).figures["backlash"].axes[0]
    assert len(ax.images) == 1 and len(ax.lines[0].get_xdata()) == 0  # the loop: an image; its line is the legend's
