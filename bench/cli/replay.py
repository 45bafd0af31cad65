"""``bench replay RUN.mcap``: a recorded run sent to Rerun with the live view's blueprint."""

from __future__ import annotations

import time
from pathlib import Path

import click

from ..errors import BenchError


@click.command()
@click.argument("path", type=click.Path(dir_okay=False))
@click.option("--rerun", "rerun_spec", default="spawn", show_default=True, metavar="MODE",
              help="spawn | serve[:PORT] | connect:URL | save:FILE.rrd")
@click.option("--speed", type=float, default=0.0, show_default=True,
              help="Replay at this multiple of real time (device time); 0: as fast as possible.")
@click.option("--from-raw", is_flag=True, help="Decode the raw frames again with today's DBC instead of the logged telemetry.")
def replay(path: str, rerun_spec: str, speed: float, from_raw: bool) -> None:
    """Send a recorded run to Rerun: the same entities, timeline and blueprint as the live stream."""
    from .. import replay as replaying
    from ..rerun_sink import RerunSink, parse_mode

    mode, target = parse_mode(rerun_spec)
    if mode == "off":
        raise BenchError("--rerun off replays to nowhere; give spawn, serve, connect:URL or save:FILE.rrd")
    if speed < 0:
        raise BenchError(f"expected --speed >= 0, but got {speed:g}")
    # the raw frames are decoded whole; the logged telemetry is streamed, a chunk at a time
    data = replaying.load(path, from_raw=True) if from_raw else None
    start = replaying.Head(data.info, data.identities) if data else replaying.head(path)
    sink = RerunSink(mode, target, info=start.info, recording_name=f"replay of {start.info.profile.name}",
                     warn=lambda t: click.echo(f"warning: {t}", err=True), paced_by_sender=True)
    if sink.url:
        click.echo(f"Rerun: serving on {sink.url}", err=True)
    t0 = time.perf_counter()
    try:
        if data is not None:
            replaying.feed(data, sink, speed)
            counts = replaying.Replayed(data.ema_count, data.load_count, len(data.events))
        else:
            counts = replaying.stream(path, sink, speed, start)
    except BenchError:
        sink.close()
        if mode == "save":  # nothing replayed: no .rrd that looks like a run
            Path(target).unlink(missing_ok=True)
        raise
    finally:
        sink.close()
    click.echo(f"replayed {counts.ema_count} EMA and {counts.load_count} load samples, {counts.event_count} events"
               f"{' (decoded from the raw frames)' if from_raw else ''} in {time.perf_counter() - t0:.2f} s")
