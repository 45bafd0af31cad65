"""``bench replay``'s one pass (bench/replay.py ``stream``): the listener gets what the whole-run load
gives, in blocks no larger than bench/ordered.py's, events at their device time, paced when asked."""

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from probe import Probe
from test_rerun import run_live

from bench import ordered, replay
from bench.cli import cli
from bench.listener import Listener
from profiles import model

FIXTURE = Path(__file__).parent / "data" / "before_named_terms_cnftsmc.mcap"


class Blocks(Probe):
    """A probe that also keeps the size and time span of every block it is given."""

    def __init__(self):
        super().__init__()
        self.blocks = []

    def on_ema_columns(self, columns):
        self.blocks.append((len(columns["t_s"]), float(columns["t_s"][0]), float(columns["t_s"][-1])))
        Listener.on_ema_columns(self, columns)


def both_ways(path: Path) -> tuple[Probe, Probe]:
    whole, streamed = Probe(), Probe()
    replay.feed(replay.load(str(path)), whole)
    replay.stream(str(path), streamed)
    return whole, streamed


def same(a: Probe, b: Probe) -> None:
    assert a.ema == b.ema and a.load == b.load and a.events == b.events
    assert a.identities == b.identities and [s.controller for s in a.starts] == [s.controller for s in b.starts]
    (x,), (y,) = a.ends, b.ends
    assert (x.end_cause, x.detail, x.passed, x.metrics) == (y.end_cause, y.detail, y.passed, y.metrics)
    assert [(v.metric, v.passed) for v in x.verdicts] == [(v.metric, v.passed) for v in y.verdicts]


def test_the_stream_gives_what_the_whole_run_gives_and_what_the_live_run_gave(tmp_path):
    live = run_live(tmp_path, "multistep", 1.0)
    whole, streamed = both_ways(tmp_path / "run.mcap")
    same(whole, streamed)
    assert streamed.ema == [tuple(s) for s in live.ema]
    # in device-time order (live, an event that is found late, a stall, arrives after later ones)
    assert streamed.events == sorted(live.events, key=lambda e: e.t_s)
    assert [k for k, _ in streamed.order][0] == "start" and [k for k, _ in streamed.order][-1] == "end"


def test_a_log_of_an_older_schema_streams_as_it_loads():
    whole, streamed = both_ways(FIXTURE)
    same(whole, streamed)
    assert len(streamed.ema) > 100


def synthetic_log(path: Path, n: int) -> None:
    """A run's log as the recorder writes it, of ``n`` made-up samples a device sent at 1 kHz, some
    logged a few places out of turn (as a busy host's reader threads can), with an event mid-way."""
    from bench.listener import Event, RunEnd, RunStart
    from bench.recorder import Recorder
    from drivers.telemetry import EmaSample, LoadSample

    recorder = Recorder(path)
    recorder.metadata("run", {"profile": "step", "controller": "pid", "duration_s": n / 1000})
    recorder.attachment("step.toml", "application/toml", model.resolve("step").read_bytes())
    recorder.on_start(RunStart({}, "pid"))
    order = np.arange(n)
    order[1000:1003] = [1002, 1000, 1001]  # two arrive after a later one
    for k in order.tolist():
        t = k / 1000
        host = 10**18 + k * 10**6
        recorder.on_ema(EmaSample(k, t, 0.1, 0.1, 3.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0, 0, 2.0, 0.0, 0.0, 0.0, host))
        recorder.on_load(LoadSample(k, t, 0.0, 0.0, 0.1, host))
        if k == n // 2:
            recorder.on_event(Event(t, "host", "state", "running", "running", host))
    recorder.on_event(Event((n - 1) / 1000, "host", "end", "complete", "", 10**18 + n * 10**6))
    recorder.on_end(RunEnd("complete", "", {}, [], True))
    recorder.close()


def test_a_long_log_comes_in_bounded_blocks_in_counter_order(tmp_path):
    """More samples than one block: several blocks, none larger than the ordered stream's (memory does
    not grow with the log); the samples in counter order, each exactly once; the event in its place."""
    n = 3 * (ordered.BLOCK + ordered.HOLD)
    synthetic_log(tmp_path / "long.mcap", n)
    got = Blocks()
    counts = replay.stream(str(tmp_path / "long.mcap"), got)
    assert counts.ema_count == len(got.ema) == counts.load_count == n and counts.late == 0
    assert len(got.blocks) >= 3 and max(size for size, _, _ in got.blocks) <= ordered.BLOCK + ordered.HOLD
    assert [s.sample_counter for s in got.ema] == list(range(n))
    (mid,) = [i for i, (kind, item) in enumerate(got.order) if kind == "event" and item.kind == "state"]
    assert got.order[mid - 1][0] == "ema" and got.order[mid - 1][1] >= (n // 2) / 1000
    same(*both_ways(tmp_path / "long.mcap"))


def test_a_paced_replay_comes_in_short_pieces_with_each_event_at_its_time(tmp_path):
    run_live(tmp_path, "multistep", 1.0)
    got = Blocks()
    replay.stream(str(tmp_path / "run.mcap"), got, speed=20.0)
    assert all(last - first < replay.PACE_S + 1e-9 for _, first, last in got.blocks)
    assert len(got.blocks) >= 9
    latest = -np.inf
    for kind, item in got.order:  # an event comes once the EMA's samples reach its time, not long before
        if kind == "ema":
            latest = item
        elif kind == "event" and np.isfinite(latest):
            assert item.t_s <= latest + 1e-9 or item.t_s >= got.ema[-1].t_s, (item, latest)


def test_a_log_without_telemetry_is_one_line(tmp_path):
    from bench.errors import BenchError
    from bench.recorder import Recorder

    recorder = Recorder(tmp_path / "empty.mcap")
    recorder.metadata("run", {"profile": "step", "controller": "pid"})
    recorder.attachment("step.toml", "application/toml", model.resolve("step").read_bytes())
    recorder.close()
    with pytest.raises(BenchError, match="holds no EMA telemetry"):
        replay.stream(str(tmp_path / "empty.mcap"), Probe())
    # the command: one line, exit 2, and no .rrd left behind
    res = CliRunner().invoke(cli, ["replay", str(tmp_path / "empty.mcap"), "--rerun", f"save:{tmp_path / 'x.rrd'}"],
                             env={"RERUN_ANALYTICS": "0"})
    assert res.exit_code == 2 and "holds no EMA telemetry" in res.output and len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "x.rrd").exists()


def test_a_replay_to_a_stream_that_stopped_goes_on_to_its_end(tmp_path):
    """The viewer went away (every send fails): the replay's blocks, held back while the sender is behind,
    are still taken off the queue, so the replay ends instead of waiting for ever."""
    import threading

    from bench import rerun_sink

    synthetic_log(tmp_path / "long.mcap", 2 * rerun_sink.MAX_WAITING_ROWS)
    warnings = []
    sink = rerun_sink.RerunSink("save", str(tmp_path / "out.rrd"), info=replay.head(str(tmp_path / "long.mcap")).info,
                                warn=warnings.append, paced_by_sender=True)

    def gone(_columns):
        raise ConnectionError("the viewer went away")

    sink._send_ema = sink._send_load = gone
    done = threading.Thread(target=lambda: replay.stream(str(tmp_path / "long.mcap"), sink), daemon=True)
    done.start()
    done.join(timeout=30)
    sink.close()
    assert not done.is_alive(), "the replay waited for a sender that could not send"
    assert warnings and "stopped" in warnings[0]
