"""The recorder's hand-over to its writer (bench/recorder.py, bench/mcapwriter.py): one batch outstanding.

The writer answers each batch once it is written, and the recorder hands over the next only then, so
that a kill of the bench and its writer together loses at most the queues' bound, one batch and the
open chunk (docs/RELIABILITY.md, "One batch outstanding"), whatever the machine's load.
"""

import pickle
import threading

from bench import mcaplog
from bench.recorder import BACKLOG_SAMPLES, Recorder
from drivers.telemetry import EmaSample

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
