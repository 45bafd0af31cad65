"""``bench inspect RUN.mcap`` and ``bench recover RUN.mcap``: read a run's log, whole or cut short by a kill."""

from __future__ import annotations

import json
from pathlib import Path

import click

from .. import mcaplog
from ..errors import BenchError


def _summary(log: mcaplog.RunLog) -> dict:
    result = log.metadata.get("result", {})
    ema = log.messages.get("/ema/telemetry", [])
    counters = [m.sample_counter for _, m in ema]
    gaps = int(max(counters) + 1 - len(set(counters))) if counters else 0
    return {
        "file": str(log.path), "complete": log.complete, "stopped_reading_at": log.error or None,
        "duration_s": round(log.duration_s, 6), "messages": dict(sorted(log.counts.items())),
        "metadata": log.metadata, "attachments": sorted(log.attachments),
        "end_cause": log.end_cause, "dropped_samples": int(result["dropped_samples"]) if "dropped_samples" in result else gaps,
        "telemetry_samples": len(ema),
    }


@click.command()
@click.argument("path", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def inspect(path: str, as_json: bool) -> None:
    """Channels, message counts, duration, metadata, dropped samples and the end cause of a run's log.

    Reads a file whose writer was killed, too (everything up to the cut).
    """
    summary = _summary(mcaplog.read(path))
    if as_json:
        click.echo(json.dumps(summary))
        return
    click.echo(f"{summary['file']}: {'complete' if summary['complete'] else 'INCOMPLETE (writer did not finish; bench recover repairs it)'}")
    if summary["stopped_reading_at"]:
        click.echo(f"  read up to: {summary['stopped_reading_at']}")
    click.echo(f"  duration {summary['duration_s']:.3f} s, end cause: {summary['end_cause'] or 'unknown (no end event)'}, "
               f"telemetry samples {summary['telemetry_samples']}, dropped {summary['dropped_samples']}")
    click.echo("  topics:")
    for topic, n in summary["messages"].items():
        click.echo(f"    {topic:24s} {n:>9d}")
    click.echo(f"  attachments: {', '.join(summary['attachments']) or 'none'}")
    for name, data in summary["metadata"].items():
        click.echo(f"  [{name}]")
        for key, value in data.items():
            click.echo(f"    {key} = {value}")


@click.command()
@click.argument("path", type=click.Path(dir_okay=False, exists=False))
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None,
              help="Where to write the repaired file (default: RUN.recovered.mcap).")
def recover(path: str, output: str | None) -> None:
    """Write a complete, indexed copy of a run's log whose writer was killed."""
    src = Path(path)
    dst = Path(output) if output else src.with_suffix(".recovered.mcap")
    if dst.resolve() == src.resolve():
        raise BenchError("the output would overwrite the input; give another path with -o")
    log = mcaplog.recover(src, dst)
    total = sum(log.counts.values())
    click.echo(f"{dst}: {total} messages recovered from {src} "
               f"({'it was complete' if log.complete else 'cut at: ' + (log.error or 'end of file')})")
