"""The runner's end-of-run metrics are streamed over its sample spool in blocks (bench/runner.py
`_metrics`, bench/metrics_stream.py `of_blocks`): the metrics the whole spool read into memory gives
(bench/metrics.py `compute`, what the runner did before), and the same verdicts, on real runs, in
memory that does not grow with the run's length.

Exact for the extremes, counts, crossings and the step's times; within float rounding for the sums and
the sine fits, which add block by block where numpy adds pairwise (bench/metrics_stream.py says why)."""

import json
import math
import tracemalloc

import numpy as np
import pytest
from click.testing import CliRunner

from bench import metrics_stream, ordered, spool
from bench.cli import cli
from bench.judge import judge, metrics_for_signals
from bench.metrics import compute
from bench.runner import Runner
from bench.scope_data import with_hf
from bench.spool import SampleSpool
from drivers.dsp_params import DspParams
from drivers.telemetry import EmaSample

RUN_ENV = {"RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg", "EMA_BENCH_RUN_TELEMETRY_TIMEOUT_S": "2.0"}
SUMMED = {"chattering_a_per_s", "steady_state_error_rad", "rms_error_rad", "gain", "phase_lag_deg"}
RUNS = {  # multistep runs against its constant 20 N·m load
    "step": ("step", "--duration", "3"),
    "sinusoid": ("sinusoid", "--force-envelope", "--duration", "3"),
    "multistep": ("multistep", "--duration", "4"),
}


def _whole(runner: Runner, profile) -> object:
    """The runner's metrics as it computed them before: the whole spool in memory, bench/metrics.py's compute."""
    model = DspParams()
    data = runner.spool.columns()
    return with_hf(metrics_for_signals(profile, data, runner.readback.get("gear_ratio", model.gear_ratio),
                                       runner.readback.get("alpha_rad", model.alpha_rad),
                                       runner.devices.ema.telemetry_hz), runner.capture)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Each run's streamed metrics beside the whole spool's, caught as the runner computes them, with blocks
    of a few dozen rows so that every window and crossing straddles block boundaries."""
    out = {}
    patch = pytest.MonkeyPatch()
    patch.setattr(ordered, "HOLD", 13)
    patch.setattr(ordered, "BLOCK", 37)
    patch.setattr(spool, "ROWS_PER_READ", 29)
    streamed = Runner._metrics

    def both(self, profile):
        got = streamed(self, profile)
        caught.append((got, _whole(self, profile), profile))
        return got

    patch.setattr(Runner, "_metrics", both)
    try:
        for name, args in RUNS.items():
            caught = []
            folder = tmp_path_factory.mktemp(name)
            res = CliRunner().invoke(cli, ["run", *args, "--fast", "--json", "--output-dir", str(folder)], env=RUN_ENV)
            assert res.exit_code in (0, 1), res.output
            assert len(caught) == 1
            out[name] = (*caught[0], json.loads(res.stdout))
    finally:
        patch.undo()
    return out


@pytest.mark.parametrize("kind", list(RUNS))
def test_the_runs_streamed_metrics_are_the_whole_spools(runs, kind):
    got, want, profile, result = runs[kind]
    a, b = want.as_dict(), got.as_dict()
    assert a.keys() == b.keys()
    for name in a:
        if name in SUMMED and a[name] is not None:
            assert b[name] == pytest.approx(a[name], rel=1e-9, abs=1e-12), name
        else:
            assert b[name] == a[name] or (a[name] != a[name] and b[name] != b[name]), (name, a[name], b[name])
    assert [v.passed for v in judge(want, profile.limits)] == [v.passed for v in judge(got, profile.limits)]
    assert result["metrics"] == pytest.approx(b, nan_ok=True)  # what the run reported is the streamed answer
    assert result["samples"] > 2000


def test_a_sample_too_late_for_the_stream_is_refused_and_the_runner_sorts_the_whole_spool(monkeypatch):
    monkeypatch.setattr(ordered, "HOLD", 4)
    monkeypatch.setattr(ordered, "BLOCK", 4)
    s = _filled(200, late_by=50)
    with pytest.raises(metrics_stream.LateSamples, match="1 sample"):
        metrics_stream.of_blocks(lambda: s.blocks(s.rows(), 16), "sinusoid", SINE, 30.0, 0.02, 1000.0)
    assert s.columns()["sample_counter"].tolist() == list(range(200))  # the fallback's order
    s.close()


SINE = {"amplitude_rad": 0.1, "frequency_hz": 2.0}
STEP = {"amplitude_rad": 0.2, "start_s": 0.1}


def _filled(n: int, late_by: int = 0) -> SampleSpool:
    """A spool of ``n`` samples of a lagging sine (counter order; with ``late_by``, sample 10 arrives that
    many rows late)."""
    s = SampleSpool()
    rng = np.random.default_rng(1)
    order = list(range(n))
    if late_by:
        order.remove(10)
        order.insert(10 + late_by, 10)
    for c in order:
        t = c / 1000.0
        ref = 0.1 * math.sin(4 * math.pi * t)
        y = 0.095 * math.sin(4 * math.pi * t - 0.1) + 1e-4 * rng.standard_normal()
        iq = 5 * math.cos(4 * math.pi * t) + rng.standard_normal()
        s.on_ema(EmaSample(c, t, y, ref, 30 * y + 0.03 * math.sin(40 * t), 0.0, 0.0, iq, iq + 0.1, 0.1,
                           float(c % 97 == 0), float(c % 89 == 0), 20.0, 3.0, 0.0, 0.0, 0.0))
    return s


def _peak_bytes(fn) -> int:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("kind, params", [("sinusoid", SINE), ("step", STEP)])
def test_the_runs_metrics_take_memory_that_does_not_grow_with_its_length(kind, params):
    """Peak traced allocations of the metrics over a spool 4 times as long, in bytes per added sample: the
    stream's holds what bench/ordered.py holds back (a few MB), the whole spool's (the runner's before)
    grows by its 136 bytes a sample and more. Both lengths are whole numbers of the spool's read blocks, so
    that the tail the stream holds back at the end is the same size in both."""
    short, long_ = 3 * 16384, 12 * 16384  # both past what the stream holds back (HOLD + BLOCK rows)
    peaks, whole = {}, {}
    for n in (short, long_):
        s = _filled(n)
        rows = s.rows()
        peaks[n] = _peak_bytes(lambda s=s, rows=rows: metrics_stream.of_blocks(lambda: s.blocks(rows), kind, params,
                                                                               30.0, 0.02, 1000.0))
        whole[n] = _peak_bytes(lambda s=s, rows=rows: compute(s.columns(rows), kind, params, 30.0, 0.02, 1000.0))
        s.close()
    per_sample = (peaks[long_] - peaks[short]) / (long_ - short)
    per_sample_whole = (whole[long_] - whole[short]) / (long_ - short)
    assert per_sample_whole > 136  # the measure sees a run held whole
    assert per_sample < 1, (peaks, per_sample)  # measured: 0.0007 and 0.016 (233 and 185 held whole)
