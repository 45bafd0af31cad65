"""The MCAP reader on damaged and cut-short logs: readable from the first second, CRCs checked, only
truncation called truncation, recovery keeps every message, inspect streams."""

import json
import shutil

import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap.writer import Writer

from bench import mcaplog, mcaprecover
from bench.cli import cli
from bench.mcapwriter import McapSink

ENV = {"RERUN_ANALYTICS": "0"}


@pytest.fixture(scope="module")
def run_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    res = CliRunner().invoke(cli, ["run", "step", "--duration", "1", "--json", "--output-dir", str(out)], env=ENV)
    assert res.exit_code in (0, 1), res.output
    return json.loads(res.stdout)["mcap"]


def _chunks(path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary().chunk_indexes


def test_until_data_reads_the_runs_description_and_stops_at_the_first_chunk(run_file):
    whole = mcaplog.read(run_file, topics=set())
    head = mcaplog.read(run_file, topics=set(), until_data=True)
    assert head.metadata["run"] == whole.metadata["run"] and "result" in whole.metadata
    assert "result" not in head.metadata  # written after the run: beyond the first chunk
    assert head.time_range_ns is None and whole.time_range_ns is not None  # no chunk was read
    assert head.attachments.keys() == whole.attachments.keys() and not head.error and not head.corruption


def test_a_log_killed_before_its_first_chunk_is_read_and_recovered(tmp_path):
    path = tmp_path / "early.mcap"
    sink = McapSink(path, "test")
    sink.write_batch({"other": [("metadata", "run", {"profile": "step"}),
                                ("attachment", "step.toml", "application/toml", b"kind = 'step'", 1)],
                      "ema": [], "load": [], "frames": {}})
    sink.flush()  # the header, metadata and attachment on disk; no chunk yet; the writer then killed
    log = mcaplog.read(path)
    assert log.truncated is False and not log.complete and log.metadata["run"] == {"profile": "step"}
    assert list(log.attachments) == ["step.toml"]
    res = CliRunner().invoke(cli, ["inspect", str(path), "--json"], env=ENV)
    assert res.exit_code == 0 and json.loads(res.stdout)["attachments"] == ["step.toml"], res.output
    mcaprecover.recover(path, tmp_path / "fixed.mcap")
    with open(tmp_path / "fixed.mcap", "rb") as f:
        reader = make_reader(f)
        assert [a.name for a in reader.iter_attachments()] == ["step.toml"]
        assert {m.name for m in reader.iter_metadata()} == {"run", "recovery"}


def test_a_flipped_byte_in_a_chunk_is_corruption_at_its_offset(run_file, tmp_path):
    chunk = _chunks(run_file)[0]
    bad = tmp_path / "bad.mcap"
    shutil.copy(run_file, bad)
    data = bytearray(bad.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length - 10] ^= 0x01  # inside its compressed records
    bad.write_bytes(bytes(data))
    log = mcaplog.read(bad)
    assert not log.truncated and log.complete
    assert any(f"chunk at byte {chunk.chunk_start_offset}" in c for c in log.corruption), log.corruption
    assert any("data section" in c for c in log.corruption)  # the whole-file CRC sees it too
    whole = mcaplog.read(run_file)
    assert not whole.corruption and sum(log.counts.values()) < sum(whole.counts.values())
    res = CliRunner().invoke(cli, ["inspect", str(bad)], env=ENV)
    assert res.exit_code == 0 and "CORRUPT" in res.output and f"byte {chunk.chunk_start_offset}" in res.output


def test_a_flipped_byte_in_an_attachment_is_caught_by_its_crc(run_file, tmp_path):
    with open(run_file, "rb") as f:
        index = next(a for a in make_reader(f).get_summary().attachment_indexes.__iter__() if a.name == "step.toml")
    bad = tmp_path / "bad.mcap"
    data = bytearray(open(run_file, "rb").read())
    data[index.offset + index.length - 8] ^= 0x20  # in the attachment's data
    bad.write_bytes(bytes(data))
    log = mcaplog.read(bad)
    assert "step.toml" not in log.attachments
    assert any(f"attachment 'step.toml' at byte {index.offset}" in c for c in log.corruption)


def test_only_a_cut_is_called_truncation(run_file, tmp_path):
    size = len(open(run_file, "rb").read())
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(open(run_file, "rb").read()[: size // 2])
    log = mcaplog.read(cut)
    assert log.truncated and log.error.startswith("truncated: ") and not log.corruption
    # a length flipped to run past the end of a closed file is damage, not a cut
    chunk = _chunks(run_file)[1]
    data = bytearray(open(run_file, "rb").read())
    data[chunk.chunk_start_offset + 8] ^= 0x40  # the top byte of the chunk's record length
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    log = mcaplog.read(bad)
    assert not log.truncated and log.error.startswith("corrupt: ") and log.corruption


def test_recover_keeps_the_messages_of_channels_without_a_decoder(tmp_path):
    path = tmp_path / "mixed.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        opaque = w.register_channel("/vendor/blob", "x-vendor", 0)  # no schema: nothing here decodes it
        for i in range(5):
            w.add_message(opaque, i, bytes([i]) * 3, i)
        w.flush()  # one chunk on disk, then no finish(): a killed writer
    fixed = tmp_path / "fixed.mcap"
    mcaprecover.recover(path, fixed)
    with open(fixed, "rb") as f:
        messages = [(c.topic, m.data) for _, c, m in make_reader(f).iter_messages()]
    assert messages == [("/vendor/blob", bytes([i]) * 3) for i in range(5)]


def test_inspect_streams_the_telemetry(run_file, monkeypatch):
    """inspect keeps no telemetry message in memory: only the events are decoded into a list."""
    kept = {}
    real_read = mcaplog.read

    def spy(*args, **kwargs):
        log = real_read(*args, **kwargs)
        kept.update({topic: len(msgs) for topic, msgs in log.messages.items()})
        return log

    monkeypatch.setattr(mcaplog, "read", spy)
    res = CliRunner().invoke(cli, ["inspect", str(run_file), "--json"], env=ENV)
    summary = json.loads(res.stdout)
    assert summary["telemetry_samples"] == 1000 and summary["dropped_samples"] == 0
    assert set(kept) <= {"/events"}


def _decompressions(monkeypatch) -> list:
    calls = []
    original = mcaplog._ChunkState.decompress
    monkeypatch.setattr(mcaplog._ChunkState, "decompress", lambda self, *a: (calls.append(1), original(self, *a))[1])
    return calls


def _events(log) -> list:
    return [(t, m.SerializeToString()) for t, m in log.messages["/events"]]


def test_reading_one_topic_of_a_closed_log_skips_the_chunks_that_hold_none_of_it(run_file, monkeypatch):
    """The chunks' message indexes say which channels each holds: a chunk without the topic is counted, not read."""
    calls = _decompressions(monkeypatch)
    whole = mcaplog.read(run_file)
    read_all = len(calls)
    events = mcaplog.read(run_file, topics={"/events"})
    assert read_all == len(_chunks(run_file)) and 0 < len(calls) - read_all < read_all, (read_all, len(calls))  # some skipped
    assert events.counts == whole.counts and _events(events) == _events(whole) and events.end_cause == whole.end_cause
    assert events.time_range_ns == whole.time_range_ns and events.metadata == whole.metadata
    assert events.complete and not events.corruption and not events.error


def test_a_flipped_byte_in_a_skipped_chunk_is_still_found(run_file, tmp_path, monkeypatch):
    whole = mcaplog.read(run_file)
    times = {t for t, _ in whole.messages["/events"]}
    quiet = next(c for c in _chunks(run_file)
                 if not any(c.message_start_time <= t <= c.message_end_time for t in times))  # holds no event
    bad = tmp_path / "bad.mcap"
    data = bytearray(open(run_file, "rb").read())
    data[quiet.chunk_start_offset + quiet.chunk_length - 10] ^= 0x01
    bad.write_bytes(bytes(data))
    log = mcaplog.read(bad, topics={"/events"})
    assert any("data section" in c for c in log.corruption), log.corruption
    assert _events(log) == _events(whole)


def test_a_log_cut_short_is_read_chunk_by_chunk_whatever_the_topics(run_file, tmp_path, monkeypatch):
    """No summary to name the channels up front: every chunk is read, as before."""
    cut = tmp_path / "cut.mcap"
    data = open(run_file, "rb").read()
    cut.write_bytes(data[: len(data) * 3 // 4])
    calls = _decompressions(monkeypatch)
    whole = mcaplog.read(cut)
    read_all = len(calls)
    events = mcaplog.read(cut, topics={"/events"})
    assert len(calls) == 2 * read_all and events.counts == whole.counts and events.truncated
