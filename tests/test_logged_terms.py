"""The controller's two telemetry terms in the log: named as frame D names them for the run's controller
(bench/schemas.py), at the field numbers the generic ctrl_a, ctrl_b had; and a log written before they were
named (tests/data/before_named_terms_cnftsmc.mcap, written by commit eda39fd: ``bench run step --controller
cnftsmc --duration 0.3 --fast --scope channels=i_q_a+ctrl_a+ctrl_b,length_samples=1000``) still reads, replays,
reports and exports, under the same names as a new one."""

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from google.protobuf import descriptor_pb2

from bench import mcaplog, replay, rundata, schemas
from bench.cli import cli
from bench.mdf4 import allow_asammdf
from drivers.telemetry import EmaSample
from probe import Probe

OLD = Path(__file__).resolve().parent / "data" / "before_named_terms_cnftsmc.mcap"
ENV = {"RERUN_ANALYTICS": "0"}
CONTROLLERS = ("cnftsmc", "pid", "binv")


def bench(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], env=ENV, catch_exceptions=False)


@pytest.fixture(scope="module")
def new(tmp_path_factory):
    """The same run as the old log's, by today's bench."""
    out = tmp_path_factory.mktemp("runs")
    res = bench("run", "step", "--controller", "cnftsmc", "--duration", "0.3", "--fast", "--json", "--output-dir", out,
                "--scope", "channels=i_q_a+ctrl_a+ctrl_b,length_samples=1000")
    assert res.exit_code in (0, 1), res.output  # 0.3 s does not settle: limits fail, the log is whole
    return Path(json.loads(res.stdout)["mcap"])


def fields_of(path: Path, topic: str) -> tuple[str, dict[int, str]]:
    """The message type of ``topic`` in the log and its fields by number, from the log's own schema."""
    log = mcaplog.read(path, topics=set())
    (channel,) = [c for c in log.channels.values() if c.topic == topic]
    schema = log.schemas[channel.schema_id]
    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    name = schema.name.rpartition(".")[2]
    (message,) = [m for f in files.file for m in f.message_type if m.name == name]
    return schema.name, {f.number: f.name for f in message.field}


def test_the_old_log_is_what_it_claims():
    assert fields_of(OLD, "/ema/telemetry")[0] == "ema_bench.EmaTelemetry"
    assert mcaplog.read(OLD, topics=set()).metadata["run"]["git_commit"].startswith("eda39fd")


def test_each_controller_has_a_type_whose_terms_are_frame_ds_at_the_same_numbers():
    generic = dict(enumerate(EmaSample._fields, start=1))
    for controller in CONTROLLERS:
        fields = dict(enumerate((n for n, _ in schemas.messages()[schemas.telemetry_type(controller)]), start=1))
        a, b = (number for number, name in generic.items() if name in schemas.TERMS)
        assert (fields[a], fields[b]) == schemas.term_names(controller)
        assert {n: v for n, v in fields.items() if n not in (a, b)} == {n: v for n, v in generic.items() if n not in (a, b)}
    assert schemas.term_names("cnftsmc") == ("s1_rad", "s2_rad")  # frame D's names carry their units
    assert schemas.term_names("binv") == ("load_torque_hat_nm", "flank_offset_rad")
    assert len({schemas.telemetry_type(c) for c in (None, *CONTROLLERS)}) == 4


def test_a_new_log_names_the_terms_and_the_old_one_numbers_them_alike(new):
    new_type, new_fields = fields_of(new, "/ema/telemetry")
    old_type, old_fields = fields_of(OLD, "/ema/telemetry")
    assert new_type == "ema_bench.EmaTelemetrySmc" and fields_of(new, "/ema/scope")[0] == "ema_bench.ScopeSampleSmc"
    # the capture's description keeps the DBC's channel names (what --scope takes), with the terms' units
    scope_meta = mcaplog.read(new, topics=set()).metadata["scope"]
    assert (scope_meta["channels"], scope_meta["units"]) == ("i_q_a,ctrl_a,ctrl_b", "A,rad,rad")
    changed = {n for n in old_fields if old_fields[n] != new_fields[n]}
    assert [(old_fields[n], new_fields[n]) for n in sorted(changed)] == [("ctrl_a", "s1_rad"), ("ctrl_b", "s2_rad")]
    # the compiled decoder (by number) and the message path (by name) agree on the new log
    by_columns = mcaplog.read(new, topics=set(), columns={"/ema/telemetry"}).telemetry()
    by_messages = mcaplog.read(new, topics={"/ema/telemetry"}).telemetry()
    assert list(by_columns) == list(by_messages) and "s1_rad" in by_columns
    for name in by_columns:
        np.testing.assert_array_equal(by_columns[name], by_messages[name], err_msg=name)


@pytest.mark.parametrize("which", ["old", "new"])
def test_read_back_either_log_gives_the_wires_names(which, new):
    path = OLD if which == "old" else new
    run = rundata.load_run(path)
    assert tuple(run.ema) == EmaSample._fields  # ctrl_a, ctrl_b in memory, whatever the log calls them
    assert np.isfinite(run.ema["ctrl_a"]).all() and np.any(run.ema["ctrl_a"] != 0)
    assert run.capture.channels == ("i_q_a", "ctrl_a", "ctrl_b") and np.any(run.capture.values("ctrl_a") != 0)
    recorded = replay.load(str(path))
    probe = Probe()
    replay.feed(recorded, probe)
    assert len(probe.ema) == 300 and probe.starts[0].controller == "cnftsmc"
    assert [s.ctrl_b for s in probe.ema] == run.ema["ctrl_b"].tolist()


def test_the_old_and_the_new_log_carry_the_same_terms(new):
    """The same run, written before and after: the terms are equal where they are named differently."""
    old, now = rundata.load_run(OLD), rundata.load_run(new)
    for name in ("ctrl_a", "ctrl_b", "theta_s_rad"):
        np.testing.assert_array_equal(old.ema[name], now.ema[name], err_msg=name)


@pytest.mark.parametrize("which", ["old", "new"])
def test_exports_report_and_inspect_show_frame_ds_names_with_units(which, new, tmp_path):
    path = tmp_path / "run.mcap"
    shutil.copy(OLD if which == "old" else new, path)
    ctrl_a = rundata.load_run(path).ema["ctrl_a"]

    assert bench("export", path, "--format", "csv", "-o", tmp_path / "run.csv").exit_code == 0
    with open(tmp_path / "run.csv", newline="") as f:
        rows = list(csv.reader(f))
    header = rows[0]
    assert "s1_rad" in header and "s2_rad" in header and "ctrl_a" not in header
    np.testing.assert_array_equal([float(r[header.index("s1_rad")]) for r in rows[1:]], ctrl_a)

    allow_asammdf()
    asammdf = pytest.importorskip("asammdf")
    assert bench("export", path, "--format", "mf4", "-o", tmp_path / "run.mf4").exit_code == 0
    mdf = asammdf.MDF(tmp_path / "run.mf4")
    try:
        names = {c.name for g in mdf.groups for c in g.channels}
        assert {"s1_rad", "s2_rad", "scope.s1_rad", "scope.s2_rad"} <= names and not names & {"ctrl_a", "scope.ctrl_a"}
        ema = next(i for i, g in enumerate(mdf.groups) if g.channel_group.acq_name == "EMA telemetry")
        assert mdf.get("s1_rad", group=ema).unit == "rad" and mdf.get("scope.s2_rad").unit == "rad"
        np.testing.assert_array_equal(mdf.get("s1_rad", group=ema).samples, ctrl_a)
    finally:
        mdf.close()

    res = bench("report", path, "--json", "--out", tmp_path / "report")
    assert res.exit_code in (0, 1), res.output
    report = json.loads(res.stdout)
    assert report["scope"]["channels"] == ["i_q_a", "s1_rad", "s2_rad"] and set(report["scope"]["hf_rms"]) == {
        "i_q_a", "s1_rad", "s2_rad"}
    page = Path(report["html"]).read_text()
    assert "<td>s1_rad</td><td>rad</td>" in page and "ctrl_a" not in page.replace("ctrl_a+ctrl_b", "")

    res = bench("inspect", path, "--json")
    ema = json.loads(res.stdout)["ema_telemetry"]
    assert ema["type"] == ("ema_bench.EmaTelemetry" if which == "old" else "ema_bench.EmaTelemetrySmc")
    assert ema["terms"] == [{"field": "ctrl_a", "name": "s1_rad", "unit": "rad"},
                            {"field": "ctrl_b", "name": "s2_rad", "unit": "rad"}]
    assert "s1_rad (rad), s2_rad (rad)" in bench("inspect", path).output


def test_a_recorder_not_told_the_controller_writes_the_generic_type(tmp_path):
    from bench.recorder import Recorder

    recorder = Recorder(tmp_path / "run.mcap")
    recorder.on_ema(EmaSample(*range(16), 1))
    recorder.close()
    assert fields_of(tmp_path / "run.mcap", "/ema/telemetry")[0] == "ema_bench.EmaTelemetry"
    assert rundata.schemas.sample_names(mcaplog.read(tmp_path / "run.mcap").telemetry())["ctrl_a"].tolist() == [14.0]
