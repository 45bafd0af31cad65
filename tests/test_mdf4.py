"""``bench export --format mf4``: read back with asammdf, every channel against the MCAP it came from."""

import json
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from bench import mcaplog
from bench.cli import cli
from drivers import catalogue
from bench.mdf4 import allow_asammdf
from drivers.ema import FRAME_D

allow_asammdf()  # importing bench.cli kept python-can from loading it; this test reads MDF4 with it
asammdf = pytest.importorskip("asammdf")

ENV = {"RERUN_ANALYTICS": "0"}
GROUPS = {"/ema/telemetry": "EMA telemetry", "/load_sim/telemetry": "load simulator telemetry"}


def bench(*args):
    return CliRunner().invoke(cli, list(args), env=ENV, catch_exceptions=False)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    res = bench("run", "step", "--controller", "cnftsmc", "--duration", "0.3", "--json", "--output-dir", str(out))
    assert res.exit_code in (0, 1), res.output  # 0.3 s may not settle: limits may fail, the log is whole
    run = json.loads(res.stdout)
    mf4 = out / "run.mf4"
    res = bench("export", run["mcap"], "--format", "mf4", "-o", str(mf4))
    assert res.exit_code == 0, res.output
    mdf = asammdf.MDF(mf4)
    yield run["mcap"], mdf
    mdf.close()


def logged_telemetry(path, topic):
    """The topic's fields and its publish times (the device time, ns), in sample order, as the MCAP holds them."""
    log = mcaplog.read(path, keep_raw=True, topics={topic})
    publish = np.array([m.publish_time for m in log.raw], dtype=np.int64)
    counters = np.array([m.sample_counter for _, m in log.messages[topic]])
    return log.telemetry(topic), publish[np.argsort(counters, kind="stable")]


def group_index(mdf, acq_name):
    return next(i for i, g in enumerate(mdf.groups) if g.channel_group.acq_name == acq_name)


def dbc_unit(field, topic, controller="cnftsmc"):
    if field == "host_time_ns":
        return "ns"
    prefix = "EMA_TLM_" if topic.startswith("/ema") else "LOAD_TLM"
    db = catalogue.database()
    messages = [m for m in db.messages if m.name.startswith(prefix) and not m.name.startswith("EMA_TLM_D")]
    messages.append(db.get_message_by_name(FRAME_D[controller]))
    return next(s.unit or "" for m in messages for s in m.signals if s.name == field)


@pytest.mark.parametrize("topic", list(GROUPS))
def test_every_telemetry_channel_with_its_samples_units_and_device_time(exported, topic):
    path, mdf = exported
    columns, publish_ns = logged_telemetry(path, topic)
    assert columns["t_s"].size == 300
    index = group_index(mdf, GROUPS[topic])
    channels = {c.name for c in mdf.groups[index].channels} - {"time"}
    assert channels == set(columns) - {"t_s"}  # the log names the controller's terms as frame D does (s1_rad)
    for field, values in columns.items():
        if field == "t_s":
            continue
        sig = mdf.get(field, group=index)
        np.testing.assert_array_equal(sig.samples, values, err_msg=field)
        np.testing.assert_allclose(sig.timestamps, publish_ns / 1e9, rtol=0, atol=1e-12, err_msg=field)
        assert sig.unit == dbc_unit(field, topic), field
    assert mdf.get("theta_s_rad", group=group_index(mdf, GROUPS["/ema/telemetry"])).unit == "rad"
    if topic == "/ema/telemetry":
        assert {"s1_rad", "s2_rad"} <= channels and not {"ctrl_a", "ctrl_b"} & channels
        assert mdf.get("s1_rad", group=index).unit == "rad"


def test_the_raw_frames_are_a_can_bus_log(exported):
    path, mdf = exported
    frames = sorted(mcaplog.read(path, topics={"/frames"}).frames(), key=lambda f: f[4])
    start_ns = min(f[4] for f in frames if f[2] == catalogue.frame_id("START") and not f[1])
    assert mdf.header.abs_time == start_ns
    data, name, _ = mdf.extract_attachment(0)  # the DBC travels with the bus log
    assert (bytes(data), str(name)) == (catalogue.DBC_PATH.read_bytes(), "ema_bench.dbc") and len(mdf.attachments) == 1
    buses = list(dict.fromkeys(f[0] for f in frames))
    assert set(mdf.bus_logging_map["CAN"]) == set(range(1, len(buses) + 1))
    for channel, bus in enumerate(buses, start=1):
        index = group_index(mdf, bus)
        group = mdf.groups[index]
        assert group.channel_group.acq_source.bus_type == asammdf.blocks.v4_constants.BUS_TYPE_CAN
        mine = [f for f in frames if f[0] == bus]
        ids = mdf.get("CAN_DataFrame.ID", group=index)
        data = mdf.get("CAN_DataFrame.DataBytes", group=index, samples_only=True)[0]
        lengths = mdf.get("CAN_DataFrame.DataLength", group=index, samples_only=True)[0]
        direction = mdf.get("CAN_DataFrame.Dir", group=index, samples_only=True)[0]
        bus_channel = mdf.get("CAN_DataFrame.BusChannel", group=index, samples_only=True)[0]
        assert ids.samples.tolist() == [f[2] for f in mine]
        assert [bytes(d[:n]) for d, n in zip(data, lengths)] == [bytes(f[3]) for f in mine]
        assert direction.tolist() == [0 if f[1] else 1 for f in mine]
        assert set(bus_channel.tolist()) == {channel}
        np.testing.assert_allclose(ids.timestamps, (np.array([f[4] for f in mine]) - start_ns) / 1e9, rtol=0,
                                   atol=1e-12)


def test_a_measurement_tool_decodes_the_bus_log_with_the_dbc(exported):
    """asammdf's own bus-logging decoder, given the DBC, finds in the raw frames the telemetry the bench logged."""
    path, mdf = exported
    decoded = mdf.extract_bus_logging({"CAN": [(str(catalogue.DBC_PATH), 0)]})
    logged = mcaplog.read(path, topics={"/ema/telemetry"}).telemetry("/ema/telemetry")
    for name in ("theta_s_rad", "i_q_a", "s1_rad"):
        np.testing.assert_allclose(decoded.get(name).samples, logged[name], rtol=0, atol=1e-9, err_msg=name)
    decoded.close()


def test_bad_output_names_and_inputs_are_refused(exported, tmp_path):
    path, _ = exported
    res = CliRunner().invoke(cli, ["export", path, "--format", "mf4", "-o", str(tmp_path / "run.mdf")], env=ENV)
    assert res.exit_code == 2 and "ending in .mf4" in res.output and not (tmp_path / "run.mdf").exists()
    not_mcap = tmp_path / "x.mcap"
    not_mcap.write_bytes(b"hello")
    res = CliRunner().invoke(cli, ["export", str(not_mcap), "--format", "mf4", "-o", str(tmp_path / "x.mf4")],
                             env=ENV)
    assert res.exit_code == 2 and "not an MCAP file" in res.output and "Traceback" not in res.output


def test_the_controller_terms_take_their_frame_d_units():
    from bench.mdf4 import TELEMETRY, channel_units
    from bench.schemas import logged_name

    messages = TELEMETRY["/ema/telemetry"][1]
    pid = channel_units(messages, "pid")
    assert pid["omega_ref_rad_s"][0] == "rad/s" and pid["speed_int_a"][0] == "A" and logged_name("ctrl_b", "pid") == "speed_int_a"
    assert channel_units(messages, "cnftsmc")["s1_rad"] == ("rad", "EMA_TLM_D_SMC.s1_rad")
    assert channel_units(messages, "binv")["load_torque_hat_nm"][0] == "N.m"
    unknown = channel_units(messages, "")
    assert unknown["ctrl_a"][0] == "" and logged_name("ctrl_a", "") == "ctrl_a" and unknown["u_q_v"][0] == "V"


def test_without_asammdf_the_export_says_how_to_get_it(exported, tmp_path, monkeypatch):
    path, _ = exported
    from bench import mdf4

    monkeypatch.setitem(sys.modules, "asammdf", None)  # as if it were not installed
    monkeypatch.setattr(mdf4, "allow_asammdf", lambda: None)  # and the CLI's sentinel not the reason
    res = CliRunner().invoke(cli, ["export", path, "--format", "mf4", "-o", str(tmp_path / "run.mf4")], env=ENV)
    assert res.exit_code == 2 and "ema-bench[mf4]" in res.output and not (tmp_path / "run.mf4").exists()
