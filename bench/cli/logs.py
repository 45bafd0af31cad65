"""``bench inspect RUN.mcap`` and ``bench recover RUN.mcap``: read a run's log, whole or cut short by a kill."""

from __future__ import annotations

import json
from pathlib import Path

import click

from .. import journal, mcaplog, mcaprecover
from ..errors import BenchError


class _SampleCounters:
    """The EMA's sample counters as a bitmap, streamed: gaps are counted without keeping the messages."""

    def __init__(self):
        self.seen = bytearray()
        self.samples = 0
        self.distinct = 0
        self.highest = -1

    def __call__(self, log_time: int, message) -> None:
        k = message.sample_counter
        self.samples += 1
        byte, bit = k >> 3, 1 << (k & 7)
        if byte >= len(self.seen):
            self.seen.extend(bytes(max(byte + 1 - len(self.seen), len(self.seen))))
        if not self.seen[byte] & bit:
            self.seen[byte] |= bit
            self.distinct += 1
        self.highest = max(self.highest, k)

    @property
    def gaps(self) -> int:
        return self.highest + 1 - self.distinct


def read_summary(path: str) -> dict:
    """What ``bench inspect`` prints, read in one streaming pass: memory grows with the events and
    a bit per sample, not with the messages."""
    counters = _SampleCounters()
    log = mcaplog.read(path, topics={"/events"}, handlers={"/ema/telemetry": counters})
    result = log.metadata.get("result", {})
    return {
        "file": str(log.path), "complete": log.complete, "truncated": log.truncated,
        "stopped_reading_at": log.error or None, "corruption": log.corruption,
        "duration_s": round(log.duration_s, 6), "messages": dict(sorted(log.counts.items())),
        "metadata": log.metadata, "attachments": sorted(log.attachments),
        "end_cause": log.end_cause,
        "dropped_samples": int(result["dropped_samples"]) if "dropped_samples" in result else counters.gaps,
        "telemetry_samples": counters.samples,
        "ema_telemetry": _telemetry_type(log),
        "journal": str(journal.beside(log.path)) if journal.beside(log.path).is_dir() else None,
    }


def _telemetry_type(log: mcaplog.RunLog) -> dict:
    """The EMA telemetry's message type and what its controller's two terms are, with their units (a log
    from before they were named in the log holds them as ctrl_a, ctrl_b: bench/schemas.py)."""
    from .. import schemas

    controller = log.metadata.get("run", {}).get("controller")
    channel = next((c for c in log.channels.values() if c.topic == "/ema/telemetry"), None)
    schema = log.schemas.get(channel.schema_id) if channel is not None else None
    names, units = schemas.term_names(controller), schemas.term_units(controller)
    return {"type": schema.name if schema is not None else None, "controller": controller,
            "terms": [{"field": generic, "name": name, "unit": unit} for generic, name, unit in zip(schemas.TERMS, names, units)]}


@click.command()
@click.argument("path", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def inspect(path: str, as_json: bool) -> None:
    """Channels, message counts, duration, metadata, dropped samples and the end cause of a run's log.

    Reads a file whose writer was killed, too (everything up to the cut).
    """
    summary = read_summary(path)
    if as_json:
        click.echo(json.dumps(summary))
        return
    state = "complete" if summary["complete"] else "INCOMPLETE (writer did not finish; bench recover repairs it)"
    if summary["journal"]:  # the run's journal outlived it: what the log lacks is there (bench/journal.py)
        state = (f"{'complete' if summary['complete'] else 'INCOMPLETE'} (its journal {summary['journal']} may hold "
                 f"more: bench recover writes both into a complete copy)")
    if summary["corruption"]:
        state = f"CORRUPT ({len(summary['corruption'])} damaged record(s) skipped; bench recover copies the rest)"
    click.echo(f"{summary['file']}: {state}")
    if summary["stopped_reading_at"]:
        click.echo(f"  read up to: {summary['stopped_reading_at']}")
    for damage in summary["corruption"]:
        click.echo(f"  corrupt: {damage}")
    click.echo(f"  duration {summary['duration_s']:.3f} s, end cause: {summary['end_cause'] or 'unknown (no end event)'}, "
               f"telemetry samples {summary['telemetry_samples']}, dropped {summary['dropped_samples']}")
    ema = summary["ema_telemetry"]
    if ema["type"] is not None:
        terms = ", ".join(f"{t['name']} ({t['unit'] or 'no unit'})" for t in ema["terms"])
        generic = ema["type"].endswith(".EmaTelemetry") and ema["terms"][0]["name"] != "ctrl_a"
        click.echo(f"  EMA telemetry: {ema['type']}, controller {ema['controller'] or 'not recorded'}: {terms}"
                   + (" (logged as ctrl_a, ctrl_b)" if generic else ""))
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
    log = mcaprecover.recover(src, dst)
    total = sum(log.counts.values())
    how = "it was complete" if log.complete else "cut at: " + (log.error or "end of file")
    if log.corruption:
        how += f"; {len(log.corruption)} damaged record(s) skipped: " + "; ".join(log.corruption)
    if journal.beside(src).is_dir() and journal.progress(journal.beside(src)) is None:
        how += f"; its journal {journal.beside(src)} was not used: its progress file is unreadable"
    if log.journal_records:
        how += f"; then {log.journal_records} items from its journal {journal.beside(src)}, which can now be deleted"
    click.echo(f"{dst}: {total} messages recovered from {src} ({how})")
