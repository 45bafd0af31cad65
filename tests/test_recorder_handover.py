"""The recorder's hand-over to its writer (bench/recorder.py, bench/mcapwriter.py): one batch outstanding, and
what a batch is made of.

The writer answers each batch once it is written, and the recorder hands over the next only then, so
that a kill of the bench and its writer together leaves out of the log at most the queues' bound, one
batch and the open chunk (docs/RELIABILITY.md, "One batch outstanding"), whatever the machine's load;
the run's journal holds those (tests/test_journal.py).
"""

import os
import pickle
import signal
import threading
import time

import numpy as np

from bench import batch as batch_mod
from bench import mcaplog, mcapwriter
from bench.recorder import BACKLOG_SAMPLES, Recorder
from drivers.telemetry import EmaSample
from drivers.transport import Frame, FrameBlock

SAMPLES = 20 * BACKLOG_SAMPLES


class Spy:
    """The recorder's end of the pipe, noting what crosses it in order: ("sent", kind), ("answer", kind)."""

    def __init__(self, conn):
        self._conn = conn
        self.seen: list[tuple[str, str]] = []
        self._lock = threading.Lock()

    def send_bytes(self, data) -> None:
        with self._lock:
            self.seen.append(("sent", pickle.loads(data)[0]))
        self._conn.send_bytes(data)

    def recv(self):
        message = self._conn.recv()
        with self._lock:
            self.seen.append(("answer", message[0]))
        return message

    def __getattr__(self, name):
        return getattr(self._conn, name)


def _sample(k: int) -> EmaSample:
    return EmaSample(k, k / 1000.0, 0.1, 0.1, 0.1, 0.0, 0.0, 1.0, 1.0, 0.0, 0, 0, 10.0, 0.0, 0.0, 0.0,
                     1_700_000_000_000_000_000 + k * 1_000_000)


def test_each_batch_waits_for_the_writers_answer_to_the_last(tmp_path):
    recorder = Recorder(tmp_path / "run.mcap")
    spy = recorder._conn = Spy(recorder._conn)
    try:
        for k in range(SAMPLES):  # as fast as a producer can: the queue's bound holds it back
            recorder.on_ema(_sample(k))
    finally:
        recorder.close()
    assert recorder.error is None
    sent = [i for i, (what, kind) in enumerate(spy.seen) if what == "sent" and kind == "batch"]
    assert len(sent) >= 5, spy.seen  # the producer outran the sender: batches were cut by the bound
    for before, after in zip(sent, sent[1:]):
        assert ("answer", "written") in spy.seen[before + 1:after], f"a batch was handed over unanswered: {spy.seen}"
    assert spy.seen[-2:] == [("sent", "close"), ("answer", "closed")]
    assert recorder.messages_written == SAMPLES
    log = mcaplog.read(tmp_path / "run.mcap", topics={"/ema/telemetry"})
    assert log.complete and [m.sample_counter for _, m in log.messages["/ema/telemetry"]] == list(range(SAMPLES))


def test_the_writers_answers_keep_the_counts_current_without_a_sync(tmp_path):
    """Each answer carries the writer's counts: what is written is known as the run goes."""
    recorder = Recorder(tmp_path / "run.mcap")
    try:
        for k in range(SAMPLES):
            recorder.on_ema(_sample(k))
        before_close = recorder.messages_written
    finally:
        recorder.close()
    assert 0 < before_close <= SAMPLES  # batches answered before the close, no sync asked


def _columns(first: int, k: int) -> dict:
    rows = [_sample(i) for i in range(first, first + k)]
    return {f: np.array(c) for f, c in zip(EmaSample._fields, zip(*rows))}


def test_a_batch_of_blocks_and_rows_is_one_array_in_arrival_order_every_value_exact(tmp_path):
    """A read's block of columns, rows assembled frame by frame between them: one structured array a batch,
    each field at its own type (host ns past a float's 2**53 exact)."""
    items = [_columns(0, 7), _sample(7), _sample(8), _columns(9, 5), _sample(14)]
    batch = batch_mod.samples_of(items, EmaSample._fields)
    assert batch.dtype == mcapwriter.sample_dtype(EmaSample._fields) and len(batch) == 15
    expected = [_sample(k) for k in range(15)]
    assert [tuple(row) for row in batch.tolist()] == [tuple(s) for s in expected]
    assert batch_mod.samples_of([_sample(0), _sample(1)], EmaSample._fields) == [tuple(_sample(0)), tuple(_sample(1))]
    # and through the writer, into the log
    recorder = Recorder(tmp_path / "run.mcap")
    try:
        for item in items:
            recorder.on_ema(item)
    finally:
        recorder.close()
    log = mcaplog.read(tmp_path / "run.mcap", topics={"/ema/telemetry"})
    got = [(m.sample_counter, m.t_s, m.host_time_ns) for _, m in log.messages["/ema/telemetry"]]
    assert got == [(s.sample_counter, s.t_s, s.host_time_ns) for s in expected]


def test_reads_blocks_are_merged_and_each_frame_keeps_its_reads_time():
    def block(ids, t_ns):
        ids = np.array(ids, np.int64)
        data = np.zeros((len(ids), 8), np.uint8)
        data[:, 0] = ids % 256
        return FrameBlock(ids, data, np.full(len(ids), 1, np.int64), t_ns)

    sent = Frame(0x10, b"\x01", 50, False)
    out = batch_mod.frames_of([block([1, 2], 100), block([3], 200), sent, block([4, 5, 6], 300)])
    assert len(out) == 3 and out[1] == tuple(sent)
    kind, ids, data, lens, times = out[0]
    assert kind == "block" and ids.tolist() == [1, 2, 3] and data[:, 0].tolist() == [1, 2, 3]
    assert lens.tolist() == [1, 1, 1] and times.tolist() == [100, 100, 200]
    assert out[2][1].tolist() == [4, 5, 6] and out[2][4] == 300  # a block alone keeps its one time


class _GoneBench:
    """The writer's end of the pipe when the bench was killed while a batch was being written: the batch
    arrived, and the answer finds no one (as a killed process's closed socket does)."""

    def __init__(self, batch):
        self._messages = [pickle.dumps(("batch", batch))]

    def poll(self, timeout=None):
        return bool(self._messages)

    def recv_bytes(self):
        if not self._messages:
            raise EOFError
        return self._messages.pop(0)

    def send(self, message):
        raise BrokenPipeError(32, "Broken pipe")


def test_a_bench_killed_while_its_batch_is_written_leaves_the_writer_to_finish_the_file(tmp_path):
    sink = mcapwriter.McapSink(tmp_path / "run.mcap", "ema-bench")
    batch = {"other": [], "ema": [tuple(_sample(k)) for k in range(10)], "load": [], "frames": {}}
    mcapwriter._loop(sink, _GoneBench(batch), {}, 0.0)  # returns: the answer's broken pipe is the bench's end
    sink.finish()
    log = mcaplog.read(tmp_path / "run.mcap")
    assert log.complete and log.counts["/ema/telemetry"] == 10


def test_a_writer_that_dies_while_nothing_is_queued_is_noticed_within_a_cycle(tmp_path):
    """With no batch outstanding there is no answer to wait for: the sender still looks for the writer's end."""
    recorder = Recorder(tmp_path / "run.mcap")
    told = []
    recorder.on_failure = told.append
    try:
        os.kill(recorder._process.pid, signal.SIGKILL)
        deadline = time.monotonic() + 5.0
        while recorder.error is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert recorder.error is not None and "killed by signal 9" in recorder.error
        assert told and "could not be written" in told[0]
    finally:
        recorder.close()


class _SlowBench:
    """The bench's end of the pipe during a run's set-up: batches some time apart, each answered."""

    def __init__(self, batches, gap_s: float):
        self._messages = [pickle.dumps(m) for m in batches]
        self._gap_s = gap_s

    def poll(self, timeout=None):
        return True

    def recv_bytes(self):
        if not self._messages:
            raise EOFError
        time.sleep(self._gap_s)
        return self._messages.pop(0)

    def send(self, message):
        pass


def test_what_the_recorder_writes_before_the_run_stays_ahead_of_the_first_chunk(tmp_path):
    """Before the first sample, chunks of frames do not close by wall time (FLUSH_WALL_S is for telemetry): the
    set-up's metadata (the devices' identities) stays where bench replay's head reads it."""
    frames = {"serial": [(0x10, b"\x01", 1_700_000_000_000_000_000, False, 0)]}
    empty = {"other": [], "ema": [], "load": [], "frames": {}}
    batches = [("batch", {**empty, "frames": frames}),
               ("batch", {**empty, "other": [("metadata", "ema_identity", {"serial_number": "42"})]}),
               ("close", {**empty, "ema": [tuple(_sample(k)) for k in range(10)]})]
    sink = mcapwriter.McapSink(tmp_path / "run.mcap", "ema-bench")
    assert mcapwriter._loop(sink, _SlowBench(batches, gap_s=2 * mcapwriter.FLUSH_WALL_S), {}, 0.0)
    sink.finish()
    head = mcaplog.read(tmp_path / "run.mcap", topics=set(), until_data=True)
    assert head.metadata.get("ema_identity") == {"serial_number": "42"}
