"""Every file a command writes is whole or absent: on a full disk a command says so in one line (exit 2)
and leaves neither an empty nor a half-written file behind, its own or a scratch one.

Two ways to fill a disk: a real one (a small tmpfs, filled up; needs root and mount, skipped
otherwise), and a byte quota on the files the outputs open (bench/mcapwriter.py's DiskQuota, the
one the recorder's tests use), which runs anywhere.
"""

import io
import json
import os
import stat
import subprocess

import pytest
from click.testing import CliRunner

from bench import outfiles
from bench.cli import cli
from bench.mcapwriter import DiskQuota

ENV = {"RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg"}
RUN_ENV = {**ENV, "EMA_BENCH_RUN_TELEMETRY_TIMEOUT_S": "2.0"}  # a loaded machine must not cut the runs short


def bench(*args):
    return CliRunner().invoke(cli, list(args), env=ENV)


def one_line_exit_2(res, *words):
    assert res.exit_code == 2, (res.exit_code, res.output, res.exception)
    line = res.stderr.strip()
    assert "\n" not in line and "Traceback" not in res.output, res.output
    for w in words:
        assert w in line, (w, line)


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    folder = tmp_path_factory.mktemp("runs")
    res = CliRunner().invoke(cli, ["run", "step", "--duration", "1", "--fast", "--output-dir", str(folder), "--json"],
                             env=RUN_ENV)
    assert res.exit_code in (0, 1), res.output
    return json.loads(res.stdout)["mcap"]


@pytest.fixture
def full_disk(tmp_path):
    """A 512 KiB tmpfs with every byte taken by one filler file: (folder, the filler's name)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=512k", "tmpfs", str(disk)],
                                           capture_output=True).returncode != 0:
        pytest.skip("needs root and mount to make a small tmpfs")
    try:
        fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT)
        try:
            while os.write(fd, b"\0" * 4096):
                pass
        except OSError:  # ENOSPC: full
            pass
        finally:
            os.close(fd)
        yield disk
    finally:
        subprocess.run(["umount", str(disk)], check=True)


def _left(disk) -> list[str]:
    return sorted(p.name for p in disk.iterdir() if p.name != "filler")


@pytest.mark.parametrize("free_bytes", [0, 8192], ids=["no-header", "header-only"])
def test_a_run_into_a_full_folder_is_refused_and_leaves_no_log(full_disk, free_bytes):
    # 8 KiB: the header is written, the set-up's attachments are not (refused at the check before arming)
    os.truncate(full_disk / "filler", os.path.getsize(full_disk / "filler") - free_bytes)
    res = bench("run", "step", "--duration", "1", "--fast", "--output-dir", str(full_disk))
    one_line_exit_2(res, "No space left on device")
    assert "nothing moved" in res.stderr or "could not be written" in res.stderr, res.stderr
    assert [n for n in _left(full_disk) if not n.startswith("history")] == [], "no 0-byte .mcap, no scratch file"


@pytest.mark.parametrize("command", [
    ("report", "{log}", "--out", "{disk}"),
    ("compare", "{log}", "{log}", "--out", "{disk}"),
    ("export", "{log}", "--format", "csv", "-o", "{disk}/run.csv"),
    ("export", "{log}", "--format", "blf", "-o", "{disk}/run.blf"),
    ("export", "{log}", "--format", "asc", "-o", "{disk}/run.asc"),
    ("recover", "{log}", "-o", "{disk}/run.mcap"),
], ids=lambda c: "-".join(c[:1] + tuple(a for a in c if a in ("csv", "blf", "asc"))))
def test_outputs_on_a_full_disk_are_one_line_and_leave_nothing(run_log, full_disk, command):
    args = [a.replace("{log}", run_log).replace("{disk}", str(full_disk)) for a in command]
    one_line_exit_2(bench(*args), "No space left on device", str(full_disk))
    assert _left(full_disk) == [], "no 0-byte PNG, no half a file, no scratch file"


def test_the_mf4_export_on_a_full_disk_leaves_nothing(run_log, full_disk):
    from bench.mdf4 import allow_asammdf

    allow_asammdf()  # the CLI defers asammdf's import; the command itself allows it
    pytest.importorskip("asammdf")
    res = bench("export", run_log, "--format", "mf4", "-o", str(full_disk / "run.mf4"))
    assert res.exit_code == 2 and "\n" not in res.stderr.strip(), res.output
    assert _left(full_disk) == []


def test_a_device_named_as_the_output_is_written_to_never_replaced(run_log):
    # /dev/full answers every write with ENOSPC; a scratch file renamed over it would replace the device
    one_line_exit_2(bench("export", run_log, "--format", "csv", "-o", "/dev/full"), "cannot write '/dev/full'")
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode), "/dev/full is still the device"
    assert bench("export", run_log, "--format", "csv", "-o", "/dev/null").exit_code == 0
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)


class _Quota:
    """``open`` for bench/outfiles.py whose files take ``limit`` bytes, then fail as a full disk does."""

    def __init__(self, limit: int):
        self.limit = limit

    def __call__(self, path, mode="r", **kwargs):
        raw = io.BufferedWriter(DiskQuota(path, self.limit))
        return raw if "b" in mode else io.TextIOWrapper(raw, newline=kwargs.get("newline"))


@pytest.mark.parametrize("limit", [0, 5000])
def test_outputs_past_a_byte_quota_are_absent_and_say_which_file(run_log, tmp_path, monkeypatch, limit):
    monkeypatch.setattr(outfiles, "open", _Quota(limit), raising=False)
    out = tmp_path / "out"
    one_line_exit_2(bench("report", run_log, "--out", str(out)), "No space left on device", "--out", str(out))
    one_line_exit_2(bench("export", run_log, "--format", "csv", "-o", str(out / "x.csv")), "x.csv", "-o")
    one_line_exit_2(bench("recover", run_log, "-o", str(out / "x.mcap")), "x.mcap", "-o")
    assert sorted(out.iterdir()) == []
    monkeypatch.undo()
    res = bench("report", run_log, "--out", str(out), "--json")  # and with room, every file is there, whole
    assert res.exit_code in (0, 1), res.output
    written = json.loads(res.stdout)
    assert sorted(p.name for p in out.iterdir()) == sorted(os.path.basename(p) for p in [*written["figures"], written["html"]])
    assert all(open(p, "rb").read(8) == b"\x89PNG\r\n\x1a\n" for p in written["figures"])
