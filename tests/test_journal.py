"""The recorder's journal (bench/journal.py): what the recorder is given is on disk as it is given, so that a
kill -9 of the bench, with or without its writer, loses none of it once ``bench recover`` has run.

The kills are real: a child process records, then SIGKILLs its own process group (bench and writer) or
itself alone, at a moment when the queues, the batch in the writer's hands and the open chunk all hold
samples the log does not.
"""

import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from bench import batch, journal, mcaplog, mcaprecover
from bench.errors import BenchError
from bench.recorder import Recorder
from drivers.telemetry import EmaSample, LoadSample
from drivers.transport import Frame, FrameBlock

T0_NS = 1_700_000_000_000_000_000


def _columns(first: int, n: int, fields=EmaSample._fields) -> dict:
    k = np.arange(first, first + n, dtype=np.int64)
    cols = {f: np.linspace(0.0, 1.0, n) + first for f in fields}
    cols.update(sample_counter=k, t_s=k / 1000.0, host_time_ns=T0_NS + k * 1_000_000)
    for f in ("voltage_saturated", "current_saturated"):
        if f in cols:
            cols[f] = (k % 2).astype(np.int64)
    return cols


def _block(ids, t_ns) -> FrameBlock:
    ids = np.array(ids, np.int64)
    data = np.arange(8 * len(ids), dtype=np.uint8).reshape(len(ids), 8)
    return FrameBlock(ids, data, np.full(len(ids), 8, np.int64), t_ns)


def _sample(k: int) -> EmaSample:
    return EmaSample(k, k / 1000.0, 0.1, 0.1, 0.1, 0.0, 0.0, 1.0, 1.0, 0.0, 0, 0, 10.0, 0.0, 0.0, 0.0,
                     T0_NS + k * 1_000_000)


def test_every_kind_of_item_comes_back_from_the_journal_as_it_went_in(tmp_path):
    j = journal.Journal(tmp_path / "j")
    items = [("ema", _columns(0, 5)), ("load", _columns(0, 3, LoadSample._fields)), ("ema", _sample(5)),
             (("frames", "can0"), _block([0x101, 0x102], T0_NS)), (("frames", "can0"), Frame(0x10, b"\x01\x02", 7, False)),
             ("other", ("event", "runner", "STATE", "armed", "ARMED", T0_NS, 0.0)),
             ("other", ("metadata", "run", {"profile": "step"}))]
    for key, item in items:
        j.append(journal.encode(key, item))
    j.close()
    back = list(journal.records(tmp_path / "j"))
    assert [key for key, _ in back] == [key for key, _ in items]
    for (_, got), (_, want) in zip(back, items):
        if isinstance(want, dict):
            assert set(got) == set(want) and all(np.array_equal(got[f], want[f]) for f in want)
            assert got["host_time_ns"].dtype == np.int64  # host ns exact, past 2**53
        elif isinstance(want, FrameBlock):
            assert np.array_equal(got.ids, want.ids) and np.array_equal(got.data, want.data)
            assert np.array_equal(got.lens, want.lens) and got.host_time_ns == want.host_time_ns
        else:
            assert tuple(got) == tuple(want)
    assert [k for k, _ in journal.records(tmp_path / "j", start=5)] == ["other", "other"]


def test_a_record_cut_short_or_damaged_ends_the_journal_there(tmp_path):
    j = journal.Journal(tmp_path / "j")
    for k in range(4):
        j.append(journal.encode("ema", _sample(k)))
    j.close()
    (segment,) = (tmp_path / "j").glob("*.seg")
    data = segment.read_bytes()
    segment.write_bytes(data[:-3])  # a kill in the middle of the last write
    assert [item[0] for _, item in journal.records(tmp_path / "j")] == [0, 1, 2]
    damaged = bytearray(data)
    damaged[len(data) // 2] ^= 0xFF
    segment.write_bytes(bytes(damaged))
    assert len(list(journal.records(tmp_path / "j"))) < 4


def test_small_records_are_written_together_within_a_few_kilobytes_or_at_the_next_flush(tmp_path):
    j = journal.Journal(tmp_path / "j")
    frame = Frame(0x181, bytes(range(8)), T0_NS, True, 5)
    j.append(journal.encode(("frames", "can0"), frame))
    assert list(journal.records(tmp_path / "j")) == []  # gathered, not yet written
    j.flush()
    assert list(journal.records(tmp_path / "j")) == [(("frames", "can0"), frame)]
    size = len(journal.encode(("frames", "can0"), frame))
    for _ in range(journal.BUFFER_BYTES // size + 1):  # past the buffer: written without a flush
        j.append(journal.encode(("frames", "can0"), frame))
    assert len(list(journal.records(tmp_path / "j"))) == journal.BUFFER_BYTES // size + 2
    row = journal.encode("ema", _sample(3))
    assert len(row) < 160, "a sample alone is packed, not pickled"
    j.remove()


def test_segments_the_log_holds_are_deleted_and_the_rest_read_across_segments(tmp_path):
    j = journal.Journal(tmp_path / "j", segment_bytes=1000)
    for k in range(40):
        j.append(journal.encode("ema", _sample(k)))
        j.flush()
        j.rotate()  # at every "batch"
    segments = sorted((tmp_path / "j").glob("*.seg"))
    assert len(segments) > 3
    assert [item[0] for _, item in journal.records(tmp_path / "j", start=17)] == list(range(17, 40))
    j.release(through=25)
    left = sorted(int(p.stem) for p in (tmp_path / "j").glob("*.seg"))
    assert left[0] <= 25 < (left[1] if len(left) > 1 else 40), left  # the segment holding record 25 is kept
    assert [item[0] for _, item in journal.records(tmp_path / "j", start=25)] == list(range(25, 40))
    j.remove()
    assert not (tmp_path / "j").exists()


def test_a_closed_log_leaves_no_journal_and_a_discarded_one_neither(tmp_path):
    recorder = Recorder(tmp_path / "run.mcap")
    assert journal.beside(tmp_path / "run.mcap").is_dir()
    recorder.on_ema_columns(_columns(0, 100))
    recorder.close()
    assert not journal.beside(tmp_path / "run.mcap").exists()
    assert mcaplog.read(tmp_path / "run.mcap").counts["/ema/telemetry"] == 100
    refused = Recorder(tmp_path / "refused.mcap")
    refused.close()
    refused.discard()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]


def test_a_journal_that_cannot_be_written_fails_the_run_and_the_log_is_still_finished(tmp_path, monkeypatch):
    recorder = Recorder(tmp_path / "run.mcap")
    told = []
    recorder.on_failure = told.append
    recorder.on_ema_columns(_columns(0, 50))

    def full(record):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(recorder._journal, "append", full)
    recorder.on_ema_columns(_columns(50, 50))  # queued all the same: the log may still take it
    with pytest.raises(BenchError, match="journal .* could not be written: No space left on device"):
        recorder.sync()
    recorder.close()  # the writer is well: it finishes the file (no wait for a writer that is not there)
    assert len(told) == 1 and "journal" in told[0]
    log = mcaplog.read(tmp_path / "run.mcap")
    assert log.complete and log.counts["/ema/telemetry"] == 100


# A child that records 20 reads of 100 samples (and a read's frames with each), with the writer held at one
# batch; once all are queued it kills the group (bench and writer) or itself, before anything is synced:
# the queues, the batch in the writer's hands and the open chunk are not yet in the file.
_CHILD = textwrap.dedent("""
    import os, signal, sys, time
    import numpy as np
    sys.path[:0] = [{tests!r}]
    from test_journal import _block, _columns
    from bench import recorder as recorder_mod
    from bench.recorder import Recorder
    rec = Recorder({path!r})
    rec.metadata("run", {{"profile": "step"}})
    tap = rec._journaled(("frames", "serial"), rec._frames.setdefault("serial", __import__("collections").deque()))
    for r in range(20):
        rec.on_ema_columns(_columns(100 * r, 100))
        tap(_block([0x181, 0x182, 0x183], 1_700_000_000_000_000_000 + r))
    os.kill(0 if {group!r} else os.getpid(), signal.SIGKILL)
""")


def _killed_child(tmp_path: Path, group: bool) -> Path:
    path = tmp_path / "run.mcap"
    script = _CHILD.format(tests=str(Path(__file__).parent), path=str(path), group=group)
    proc = subprocess.run([sys.executable, "-c", script], start_new_session=True, capture_output=True, timeout=120, check=False)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    return path


def _counters(path: Path) -> list[int]:
    log = mcaplog.read(path, topics={"/ema/telemetry"})
    return [m.sample_counter for _, m in log.messages["/ema/telemetry"]]


def test_bench_and_writer_killed_together_lose_nothing_the_recorder_was_given_once_recovered(tmp_path):
    path = _killed_child(tmp_path, group=True)
    assert journal.beside(path).is_dir()
    recovered = mcaprecover.recover(path, tmp_path / "fixed.mcap")
    assert recovered.journal_records > 0
    assert _counters(tmp_path / "fixed.mcap") == list(range(2000))  # each once, in order
    log = mcaplog.read(tmp_path / "fixed.mcap")
    assert log.complete and not log.corruption and log.counts["/frames"] >= 1
    assert sum(len(m.arbitration_id) for _, m in log.messages["/frames"]) == 60  # every read's frames
    assert log.metadata["run"] == {"profile": "step"}
    assert log.metadata["recovery"]["journal"].endswith(f"{recovered.journal_records} records after the log's "
                                                        f"{journal.progress(journal.beside(path))[0]}")


def test_a_bench_killed_alone_leaves_its_writer_to_write_the_journals_tail(tmp_path):
    path = _killed_child(tmp_path, group=False)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and journal.beside(path).exists():
        time.sleep(0.05)  # the writer outlives the bench: the tail, the summary, then the journal goes
    assert not journal.beside(path).exists()
    log = mcaplog.read(path)
    assert log.complete and _counters(path) == list(range(2000))


def test_recovery_without_a_journal_copies_the_log_as_before(tmp_path):
    path = _killed_child(tmp_path, group=True)
    journal.remove_beside(path)
    kept = _counters(path)
    assert len(kept) < 2000  # the kill found samples outside the file: what the journal is for
    recovered = mcaprecover.recover(path, tmp_path / "fixed.mcap")
    assert recovered.journal_records == 0 and _counters(tmp_path / "fixed.mcap") == kept


def test_the_batch_of_journal_records_is_the_senders_batch(tmp_path):
    items = [("ema", _sample(0)), ("ema", _columns(1, 3)), (("frames", "can0"), _block([1], 5)),
             (("frames", "can0"), Frame(2, b"\x00", 6, False)), ("other", ("metadata", "x", {}))]
    got = batch.of_records(items)
    assert got["ema"]["sample_counter"].tolist() == [0, 1, 2, 3] and got["other"] == [("metadata", "x", {})]
    assert got["frames"]["can0"][0][0] == "block" and got["frames"]["can0"][1] == (2, b"\x00", 6, False, 0)


def test_a_journal_whose_progress_is_unreadable_is_not_used_and_the_copy_says_so(tmp_path):
    path = _killed_child(tmp_path, group=True)
    (journal.beside(path) / "progress").write_bytes(b"garbage")
    kept = _counters(path)
    recovered = mcaprecover.recover(path, tmp_path / "fixed.mcap")
    assert recovered.journal_records == 0 and _counters(tmp_path / "fixed.mcap") == kept  # no sample twice
    meta = mcaplog.read(tmp_path / "fixed.mcap").metadata["recovery"]
    assert meta["journal"].endswith("its progress file is unreadable, not used")
