"""``bench sweep STUDY.toml`` (run a study into a Parquet table) and ``bench sweep report TABLE.parquet``."""

from __future__ import annotations

import contextlib
import json
import sys
from pathlib import Path

import click

from . import EXIT_ABORTED, EXIT_FAILED, EXIT_PASSED


class SweepGroup(click.Group):
    """``bench sweep STUDY.toml`` is ``bench sweep run STUDY.toml``; ``report`` is the other subcommand."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        first = next((a for a in args if not a.startswith("-")), None)
        if first is not None and first not in self.commands and not any(a in ("-h", "--help") for a in args[:1]):
            args = ["run", *args]
        return super().parse_args(ctx, args)


@click.group(cls=SweepGroup)
def sweep() -> None:
    """Run a study (grid, random, Latin hypercube or Monte Carlo over any --set name and the profile's
    fields, profiles x controllers) as bench sim runs into one Parquet table; or report on a table.

    \b
    bench sweep STUDY.toml [--out TABLE.parquet] [--resume] [--workers N | --scheduler tcp://HOST:PORT]
    bench sweep report TABLE.parquet [--out DIR]
    """


def execution_options(func):
    """The options every study command shares: where it runs and where its table goes."""
    for option in reversed([
        click.option("--out", "out", type=click.Path(dir_okay=False), default=None,
                     help="The Parquet table (default: STUDY.parquet beside the study file)."),
        click.option("--resume", is_flag=True, help="Complete an interrupted table: run only the missing points."),
        click.option("--force", is_flag=True, help="Replace an existing table."),
        click.option("--workers", type=int, default=None, help="Local worker processes (default: one per core; 0: in this process, for a debugger or profiler)."),
        click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
                     help="Run on this Dask distributed scheduler instead of the local pool."),
        click.option("--batch", type=click.IntRange(min=1), default=None, help="Points per task (default: automatic)."),
        click.option("--json", "as_json", is_flag=True, help="Print one JSON summary object."),
    ]):
        func = option(func)
    return func


def default_out(study_path: str, out: str | None, suffix: str = "") -> Path:
    return Path(out) if out else Path(study_path).with_suffix("").with_name(Path(study_path).stem + suffix + ".parquet")


class Progress:
    """Points done, failed and errors, and the time left, on stderr (a bar on a terminal, lines otherwise)."""

    def __init__(self):
        from rich.console import Console

        self.console = Console(stderr=True)
        self._last = 0.0
        self._bar = None

    def __call__(self, tally) -> None:
        import time

        text = (f"{tally.done}/{tally.todo} done · {tally.failed} failed limits · {tally.errors} errors"
                + ("" if tally.time_left_s is None else f" · {tally.time_left_s:.0f} s left"))
        if self.console.is_terminal:
            if self._bar is None:
                from rich.progress import BarColumn, Progress as Bar, TextColumn

                self._bar = Bar(BarColumn(), TextColumn("{task.description}"), console=self.console, transient=True)
                self._bar.start()
                self._task = self._bar.add_task(text, total=max(tally.todo, 1))
            self._bar.update(self._task, completed=tally.done, description=text)
        elif time.monotonic() - self._last > 5.0 or tally.done == tally.todo:
            self._last = time.monotonic()
            self.console.print(text, highlight=False)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


class Stopped:
    """SIGTERM ends a study as Ctrl-C does: the finished points are merged into the table first."""

    def __enter__(self):
        import signal

        def handler(signum, frame):
            raise KeyboardInterrupt

        self._previous = signal.signal(signal.SIGTERM, handler)
        return self

    def __exit__(self, *exc) -> None:
        import signal

        signal.signal(signal.SIGTERM, self._previous)


@contextlib.contextmanager
def stopping_as_abort(progress: Progress, kept: str):
    """A study's run: Ctrl-C, SIGTERM or a lost worker end it with one line saying what ``kept`` holds and
    exit 3; the progress bar is closed either way."""
    from ..study import executors

    try:
        with Stopped():
            yield
    except (KeyboardInterrupt, executors.WorkerLost) as err:
        progress.close()
        why = "interrupted" if isinstance(err, KeyboardInterrupt) else str(err)
        click.echo(f"{why}: {kept}", err=True)
        sys.exit(EXIT_ABORTED)
    finally:
        progress.close()


def summary_json(study, tally, out: Path, executor, table) -> dict:
    import pyarrow.compute as pc

    per_controller = {}
    for ctrl in sorted(set(table.column("controller").to_pylist())):
        rows = table.filter(pc.equal(table["controller"], ctrl))
        ran = rows.filter(pc.is_null(rows["error"]))
        n_pass = pc.sum(pc.cast(ran["passed"], "int64")).as_py() or 0
        per_controller[ctrl] = {"points": rows.num_rows, "passed": n_pass, "errors": rows.num_rows - ran.num_rows,
                                "pass_rate": n_pass / ran.num_rows if ran.num_rows else None}
    wall = tally.elapsed_s
    return {"study": study.name, "table": str(out), "executor": executor.description, "points": tally.total,
            "skipped": tally.skipped, "done": tally.done, "failed": tally.failed, "errors": tally.errors,
            "rows": table.num_rows, "wall_time_s": wall, "points_per_s": tally.done / wall if wall > 0 else None,
            "sim_s_per_wall_s": tally.sim_s / wall if wall > 0 else None, "controllers": per_controller}


@sweep.command("run")
@click.argument("study_file", metavar="STUDY.toml", type=click.Path(dir_okay=False))
@execution_options
def run(study_file: str, out: str | None, resume: bool, force: bool, workers: int | None, scheduler: str | None,
        batch: int | None, as_json: bool) -> None:
    """Run STUDY.toml's points into a Parquet table. Exit 0: every point ran (failed limits are results);
    1: some points could not be simulated (their error is in the table); 2: bad input; 3: interrupted."""
    from ..study import executors, model
    from ..study.sweep import run_sweep
    from ..study.table import read

    study = model.load(study_file)
    executor = executors.executor_for(scheduler, workers)
    path = default_out(study_file, out)
    progress = Progress()
    with stopping_as_abort(progress, f"the finished points are in {path}; `--resume` runs the rest"):
        tally = run_sweep(study, path, executor, resume, force, batch, progress)
    table = read(path)
    summary = summary_json(study, tally, path, executor, table)
    if as_json:
        click.echo(json.dumps(summary))
    else:
        _print_summary(summary)
    sys.exit(EXIT_FAILED if tally.errors else EXIT_PASSED)


def _print_summary(s: dict) -> None:
    click.echo(f"{s['study']}: {s['done']} points run, {s['skipped']} already in the table, {s['errors']} errors"
               f" · {s['executor']} · {s['wall_time_s']:.1f} s"
               + (f" · {s['points_per_s']:.1f} points/s, {s['sim_s_per_wall_s']:.0f} simulated s per wall s"
                  if s["done"] else ""))
    for ctrl, c in s["controllers"].items():
        rate = "n/a" if c["pass_rate"] is None else f"{100 * c['pass_rate']:.1f} %"
        click.echo(f"  {ctrl}: {c['points']} points, all limits passed in {rate}, {c['errors']} errors")
    click.echo(f"table: {s['table']}")


@sweep.command("report")
@click.argument("table_path", metavar="TABLE.parquet", type=click.Path(dir_okay=False))
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="Folder for the PNGs and the HTML page (default: beside the table).")
@click.option("--worst", type=click.IntRange(min=1), default=5, show_default=True,
              help="Worst points listed per limit, as bench sim lines.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def report(table_path: str, out_dir: str | None, worst: int, as_json: bool) -> None:
    """Per-controller metric distributions, pass rate per limit, sensitivity (Spearman rank correlation)
    of each metric to each parameter, and the worst points as bench sim lines; PNGs and one HTML page."""
    from .report_cmd import _need_matplotlib

    _need_matplotlib()
    from ..study import table
    from ..study.report import build, write

    folder = Path(out_dir) if out_dir else Path(table_path).parent
    stem = Path(table_path).stem
    rep = build(table.read(table_path), worst, folder / f"{stem}_points")
    try:
        pngs, page = write(rep, folder, stem)
    except OSError as err:
        from .report_cmd import _cannot_write

        raise _cannot_write(err, folder, "--out") from err
    if as_json:
        click.echo(json.dumps({"table": table_path, "html": str(page), "figures": [str(p) for p in pngs],
                               **rep.as_json()}))
    else:
        for line in rep.text_lines():
            click.echo(line)
        click.echo(f"report: {page}")
