"""bench validate and bench identify against a "bench" whose hardware is not the nominal model.

The simulated hardware is set away from what the DSP is told (k_T -20 %, alpha 0.013 rad, J_s +15 %,
B_s x2, current noise on), as on a real bench whose model is wrong; the full stack records the built-in
identify profile; validate must show the mismatch, identify recover it, and validate with the
identified values must show the residuals fall.
"""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from bench.cli import cli
from bench.identify import identify
from bench.rundata import load_run
from bench.validate import validate

RIG = {"k_t_nm_per_rad": 128.0, "alpha_rad": 0.013, "j_flap_kgm2": 0.46, "b_flap_nms_per_rad": 0.24,
       "current_noise_a": 0.02}
PLANT_TRUTH = {k: v for k, v in RIG.items() if k != "current_noise_a"}
TOLERANCE = {"k_t_nm_per_rad": 0.03, "j_flap_kgm2": 0.03, "alpha_rad": 0.10}  # relative


def _record(out_dir, profile: str, *extra: str) -> str:
    # these runs are the validation's data, not a test of the monitors: a starved CI machine must not cut
    # a fast run short with a telemetry timeout (tests/test_run.py tests that monitor)
    result = CliRunner().invoke(cli, ["run", profile, "--fast", "--output-dir", str(out_dir), "--json", *extra],
                                env={"EMA_BENCH_RUN_TELEMETRY_TIMEOUT_S": "5"})
    assert result.exit_code in (0, 1), result.output
    return json.loads(result.output.strip().splitlines()[-1])["mcap"]


@pytest.fixture(scope="module")
def mismatched(tmp_path_factory):
    rig = [f"--rig={k}={v}" for k, v in RIG.items()]
    return _record(tmp_path_factory.mktemp("mismatched"), "identify", *rig)


@pytest.fixture(scope="module")
def identified(mismatched):
    return identify([load_run(mismatched)])


def test_validate_shows_the_mismatch_and_the_true_plant_removes_it(mismatched):
    run = load_run(mismatched)
    nominal = {f.name: f.relative for f in validate(run).fits}
    truth = {f.name: f.relative for f in validate(run, PLANT_TRUTH).fits}
    assert nominal["gap_rad"] > 0.1 and nominal["theta_s_rad"] > 0.01
    for name in ("theta_s_rad", "gap_rad", "i_q_a"):
        assert truth[name] < nominal[name] / 3, name


def test_identify_recovers_the_hardware(identified):
    est = {e.name: e for e in identified.estimates}
    for name, tol in TOLERANCE.items():
        assert est[name].status == "identified", name
        assert est[name].value == pytest.approx(PLANT_TRUTH[name], rel=tol), name
    for e in identified.estimates:  # what it calls identified is within its interval (x3) or 5 % of the truth
        if e.status == "identified":
            truth = PLANT_TRUTH.get(e.name, getattr(load_run_params(), e.name))
            assert abs(e.value - truth) <= max(3 * e.ci95, 0.05 * abs(truth)), e
    # B_s is 0.5 % of the flap's torque beside the identify profile's damper: it must not be claimed
    assert est["b_flap_nms_per_rad"].status != "identified"


def load_run_params():
    from sim_backend.params import SimParams

    return SimParams()


def test_validate_with_the_identified_values_shows_the_residuals_fall(mismatched, identified, tmp_path):
    params = tmp_path / "identified.toml"
    from bench.identify import write_toml

    write_toml(identified, params)
    runner = CliRunner()
    before = json.loads(runner.invoke(cli, ["validate", mismatched, "--out", str(tmp_path), "--json"]).output)
    result = runner.invoke(cli, ["validate", mismatched, "--params", str(params), "--out", str(tmp_path), "--json"])
    assert result.exit_code == 0, result.output
    after = json.loads(result.output)
    for name, factor in (("theta_s_rad", 10), ("gap_rad", 5), ("i_q_a", 3)):
        assert after["signals"][name]["rms_residual"] < before["signals"][name]["rms_residual"] / factor, name
    assert (tmp_path / after["html"].rsplit("/", 1)[-1]).is_file() and len(after["figures"]) == 2


def test_identify_cli_writes_a_parameter_file_that_bench_sim_accepts(mismatched, tmp_path):
    out = tmp_path / "id.toml"
    runner = CliRunner()
    result = runner.invoke(cli, ["identify", mismatched, "--fit", "k_t_nm_per_rad,alpha_rad,j_flap_kgm2", "--out", str(out),
                                 "--json"])
    assert result.exit_code == 0, result.output
    values = json.loads(result.output)["parameters"]
    assert values["k_t_nm_per_rad"]["value"] == pytest.approx(128.0, rel=0.05)
    sim = runner.invoke(cli, ["sim", "step", "--params", str(out), "--json"])
    assert sim.exit_code in (0, 1), sim.output


def test_a_parameter_the_run_cannot_show_is_reported_not_fitted(tmp_path):
    """J_s from a run where the flap never moved (a reference below one count of the flap encoder)."""
    still = tmp_path / "still.toml"
    still.write_text('name = "still"\nduration_s = 1.0\ncontroller = "pid"\n'
                     '[reference]\nkind = "sinusoid"\namplitude_rad = 1e-5\nfrequency_hz = 1.0\n')
    log = _record(tmp_path, str(still))
    result = identify([load_run(log)], ["j_flap_kgm2"])
    (estimate,) = result.estimates
    assert estimate.status == "not identifiable" and estimate.value == estimate.start
    assert any("j_flap_kgm2 is not identifiable" in note for note in result.notes)


def test_a_log_without_what_validation_needs_gets_one_line(tmp_path, mismatched):
    from mcap.reader import make_reader
    from mcap.writer import Writer

    stripped = tmp_path / "no_readback.mcap"
    with open(mismatched, "rb") as src, open(stripped, "wb") as dst:
        reader = make_reader(src)
        writer = Writer(dst)
        writer.start()
        schemas, channels = {}, {}
        for schema, channel, message in reader.iter_messages():
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas.get(channel.schema_id, 0), channel.metadata)
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        for record in reader.iter_metadata():
            if record.name != "parameters":
                writer.add_metadata(record.name, record.metadata)
        for a in reader.iter_attachments():
            writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        writer.finish()
    result = CliRunner().invoke(cli, ["validate", str(stripped), "--out", str(tmp_path)])
    assert result.exit_code == 2
    assert "parameter readback" in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_an_aborted_run_is_refused_with_one_line(tmp_path):
    # a 2 A soft limit the envelope check would refuse; forced on the simulation backend, the run aborts
    aborted = CliRunner().invoke(cli, ["run", "identify", "--fast", "--output-dir", str(tmp_path), "--json",
                                       "--force-envelope", "--config", str(_config_with_current_limit(tmp_path, 2.0))])
    assert aborted.exit_code == 3, aborted.output
    path = json.loads(aborted.stdout.strip().splitlines()[-1])["mcap"]
    result = CliRunner().invoke(cli, ["validate", path, "--out", str(tmp_path)])
    assert result.exit_code == 2 and "not complete" in result.output, result.output


def _config_with_current_limit(tmp_path, limit_a: float):
    path = tmp_path / "bench.toml"
    path.write_text(f"[limits]\ncurrent_a = {limit_a}\n")
    return path


def test_recorded_load_is_applied_as_recorded():
    """The re-simulation's load table: linear between samples, held past the end."""
    from sim_backend.engine import table_torque

    table = np.array([0.0, 10.0, 20.0])
    assert table_torque(table, 1000.0, 0.0005) == pytest.approx(5.0)
    assert table_torque(table, 1000.0, 0.5) == 20.0
    assert table_torque(table, 1000.0, -1.0) == 0.0
