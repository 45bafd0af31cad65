"""The DBC's summary (drivers/dbc_summary.py) is cantools' reading of the file, kept in __pycache__ and rebuilt
when the file changes; a process on the wire then starts without cantools."""

import json
import os
import subprocess
import sys

from drivers import catalogue, dbc_summary
from drivers.codec import Codec

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_the_summary_is_cantools_reading_of_the_dbc():
    db = catalogue.database()
    summary = catalogue.summary()
    assert summary == dbc_summary.of_database(db)
    assert [m.name for m in summary.messages] == [m.name for m in db.messages]
    for ours, theirs in zip(summary.messages, db.messages):
        assert (ours.frame_id, ours.length, ours.is_extended_frame, ours.is_multiplexed()) == (
            theirs.frame_id, theirs.length, theirs.is_extended_frame, theirs.is_multiplexed())
        for s, t in zip(ours.signals, theirs.signals, strict=True):
            assert (s.name, s.start, s.length, s.byte_order, s.is_signed, s.is_float, s.unit) == (
                t.name, t.start, t.length, t.byte_order, t.is_signed, t.is_float, t.unit)
            assert (type(s.scale), s.scale, type(s.offset), s.offset) == (type(t.scale), t.scale, type(t.offset), t.offset)
            assert s.choices == (None if t.choices is None else {int(k): str(v) for k, v in t.choices.items()})
    assert summary.value_tables == {n: {int(k): str(v) for k, v in t.items()} for n, t in db.dbc.value_tables.items()}
    assert summary.version == db.version


def test_the_codec_from_the_summary_is_the_codec_from_cantools():
    ours, theirs = Codec(catalogue.summary()), Codec(catalogue.database())
    for a, b in zip(ours.messages, theirs.messages, strict=True):
        assert (a.name, a.frame_id, a.length, a.signals) == (b.name, b.frame_id, b.length, b.signals)
        payload = bytes(range(1, a.length + 1))
        assert a.decode(payload) == b.decode(payload)
        assert a.encode(a.decode(payload)) == b.encode(b.decode(payload))


def test_the_cache_round_trips_and_a_changed_or_damaged_file_is_rebuilt(tmp_path):
    dbc = tmp_path / "bench.dbc"
    dbc.write_bytes(catalogue.DBC_PATH.read_bytes())
    parsed = []

    def database():
        parsed.append(1)
        return catalogue.database()

    first = dbc_summary.load(dbc, database)
    assert len(parsed) == 1 and dbc_summary.cache_path(dbc).is_file()
    assert dbc_summary.load(dbc, database) == first and len(parsed) == 1  # read from the cache
    dbc_summary.cache_path(dbc).write_text("{not json")
    assert dbc_summary.load(dbc, database) == first and len(parsed) == 2  # damaged: parsed again, rewritten
    assert json.loads(dbc_summary.cache_path(dbc).read_text())["messages"]
    old = dbc_summary.cache_path(dbc)
    dbc.write_bytes(dbc.read_bytes() + b"\n")  # an edit: a cache of its own
    assert dbc_summary.cache_path(dbc) != old
    assert dbc_summary.load(dbc, database) == first and len(parsed) == 3
    assert not list(tmp_path.glob("__pycache__/*.tmp"))


def test_an_unwritable_cache_folder_still_gives_the_summary(tmp_path):
    dbc = tmp_path / "bench.dbc"
    dbc.write_bytes(catalogue.DBC_PATH.read_bytes())
    (tmp_path / "__pycache__").write_text("a file where the folder would be")
    assert dbc_summary.load(dbc, catalogue.database) == catalogue.summary()


def test_the_wire_starts_without_cantools():
    """A link with its codec, the enumerations and the frame table, in a fresh interpreter once the cache is
    there (this test session made it): neither cantools nor python-can is imported."""
    catalogue.summary()
    code = ("import sys\nfrom drivers import catalogue, link\nlink.default_codec(); catalogue.State.RUNNING\n"
            "catalogue.frame_lengths(); catalogue.parameter_table(catalogue.NODE_EMA)\n"
            "print(sorted({'cantools', 'can'} & set(sys.modules)))")
    env = {**os.environ, "PYTHONPATH": ROOT}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"
