"""``bench report``, ``bench compare`` and ``bench export``: a recorded run afterwards."""

from __future__ import annotations

import json
from pathlib import Path

import click

from ..errors import BenchError
from . import EXIT_FAILED, EXIT_PASSED


def _need_matplotlib() -> None:
    try:
        import matplotlib  # noqa: F401
    except ImportError as err:
        raise BenchError(f"reports need matplotlib ({err}); install it: pip install 'ema-bench[figures]'") from err


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.4g}"


def _cannot_write(err: OSError, where: Path | str, option: str) -> BenchError:
    """A write that failed (read-only folder, full disk, ...) as one line saying what to do."""
    name = err.filename or where
    return BenchError(f"cannot write '{name}': {err.strerror or err}; give a writable place with {option}")


@click.command()
@click.argument("path", type=click.Path(dir_okay=False))
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="Folder for the PNGs and the HTML file (default: beside the log).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def report(path: str, out_dir: str | None, as_json: bool) -> None:
    """Metrics recomputed from the log with PASS/FAIL, figures (tracking, error, currents, phase plane;
    a Bode plot and the -3 dB bandwidth for a chirp; the backlash loop and its width for a triangle),
    and one self-contained HTML file. Exit 1 if a limit fails."""
    _need_matplotlib()
    from ..report import build_report, write_report
    from ..runsummary import summarize

    run = summarize(path)  # two streaming passes: memory bounded whatever the log's length
    rep = build_report(run)
    folder = Path(out_dir) if out_dir else Path(path).parent
    try:
        pngs, page = write_report(rep, folder)
    except OSError as err:
        raise _cannot_write(err, folder, "--out") from err
    extra = {}
    if rep.backlash is not None:
        extra["backlash_width_motor_rad"] = rep.backlash.width_motor_rad
        extra["backlash_width_flap_rad"] = rep.backlash.width_flap_rad
    if rep.response is not None:
        extra["bandwidth_hz"] = rep.bandwidth_hz
    if run.capture is not None:
        from ..scope_report import summary

        extra["scope"] = summary(run.capture, run.controller)
    if as_json:
        click.echo(json.dumps({"mcap": path, "html": str(page), "figures": [str(p) for p in pngs],
                               "metrics": rep.metrics.as_dict(), "passed": rep.passed, **extra,
                               "limits": {v.metric: {"value": v.value, "passed": v.passed} for v in rep.verdicts}}))
    else:
        from rich.console import Console

        from ..console import metrics_table

        console = Console()
        console.print(metrics_table(run.label, rep.metrics, rep.verdicts))
        for key, value in extra.items():
            if key == "scope":
                hf = ", ".join(f"{c} {_fmt(v)}" for c, v in value["hf_rms"].items())
                console.print(f"scope: {value['samples']} samples at {value['sample_rate_hz']:g} Hz; RMS above 500 Hz: {hf}")
            else:
                console.print(f"{key}: {_fmt(value)}")
        for note in rep.notes:
            console.print(note)
        console.print(f"report: {page}")
    raise SystemExit(EXIT_PASSED if rep.passed else EXIT_FAILED)


@click.command()
@click.argument("paths", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=".", show_default=True)
@click.option("--json", "as_json", is_flag=True)
def compare(paths: tuple[str, ...], out_dir: str, as_json: bool) -> None:
    """Overlaid figures and a metrics table with deltas against the first run (e.g. PID against CNFTSMC)."""
    _need_matplotlib()
    from ..report import build_comparison, write_comparison
    from ..runsummary import summarize

    if len(paths) < 2:
        raise BenchError("expected at least two run logs to compare")
    cmp = build_comparison([summarize(p) for p in paths])
    try:
        pngs, page = write_comparison(cmp, Path(out_dir))
    except OSError as err:
        raise _cannot_write(err, out_dir, "--out") from err
    if as_json:
        click.echo(json.dumps({"runs": list(paths), "html": str(page), "figures": [str(p) for p in pngs],
                               "metrics": {n: {"values": v, "deltas": d} for n, v, d in cmp.rows()}}))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title="comparison (Δ against run 0)")
    table.add_column("metric")
    for i, run in enumerate(cmp.runs):
        table.add_column(f"{i}: {run.profile.name} · {run.controller}", justify="right")
    for i in range(1, len(cmp.runs)):
        table.add_column(f"Δ {i}", justify="right")
    for name, values, deltas in cmp.rows():
        table.add_row(name, *[_fmt(v) for v in values], *[_fmt(d) for d in deltas[1:]])
    console = Console()
    console.print(table)
    console.print(f"report: {page}")


@click.command()
@click.argument("path", type=click.Path(dir_okay=False))
@click.option("--format", "fmt", type=click.Choice(["blf", "asc", "csv", "mf4"]), required=True)
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None, help="Default: RUN.<format>.")
def export(path: str, fmt: str, output: str | None) -> None:
    """The raw frames for CAN tools (BLF, ASC: python-can's writers), the telemetry for spreadsheets (CSV), or both
    for measurement tools (MF4: ASAM MDF4 channel groups with units and a CAN bus log, with asammdf)."""
    from .. import mcaplog

    out = Path(output) if output else Path(path).with_suffix(f".{fmt}")
    if fmt == "mf4":
        _export_mf4(path, out)
        return
    if fmt == "csv":
        from ..csvexport import export as export_csv
        from ..outfiles import replacing

        with replacing(out, "-o", "w", newline="") as f:  # whole or absent on a full disk
            join = export_csv(path, f)  # streamed: memory bounded whatever the log's length
            if not join.rows:
                raise BenchError(f"'{path}' holds no EMA telemetry to export")
        late = f"; {join.late} load simulator samples logged too late to join their rows" if join.late else ""
        click.echo(f"{out}: {join.rows} samples{late}")
        return
    log = mcaplog.read(path, topics={"/frames"})
    try:
        n, buses = _export_frames(log, out, fmt)
    except OSError as err:
        raise _cannot_write(err, out, "-o") from err
    channels = ", ".join(f"{i} = {b}" for b, i in buses.items())
    click.echo(f"{out}: {n} frames (channels: {channels})")


def _export_frames(log, out: Path, fmt: str) -> tuple[int, dict[str, int]]:
    import can

    from ..outfiles import replacing

    buses: dict[str, int] = {}
    n = 0
    with replacing(out, "-o", "wb" if fmt == "blf" else "w") as f:  # whole or absent on a full disk
        writer = can.BLFWriter(f) if fmt == "blf" else can.ASCWriter(f)
        try:
            for bus, is_rx, fid, data, t_ns in sorted(log.frames(), key=lambda f: f[4]):
                channel = buses.setdefault(bus, len(buses) + 1)
                writer.on_message_received(can.Message(timestamp=t_ns / 1e9, arbitration_id=fid, data=data,
                                                       is_extended_id=False, is_rx=is_rx, channel=channel))
                n += 1
        finally:
            writer.stop()
    return n, buses


def _export_mf4(path: str, out: Path) -> None:
    from ..mdf4 import export as export_mf4

    done = export_mf4(path, out)
    groups = ", ".join(f"{name} {n} samples" for name, n in done.samples.items())
    buses = ", ".join(f"{bus} {n}" for bus, n in done.frames.items())
    click.echo(f"{done.path}: {groups or 'no telemetry'}; frames: {buses or 'none'}")
