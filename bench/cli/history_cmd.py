"""``bench history``: the results store's runs as a table, a metric's trend per unit, and ``history index``."""

from __future__ import annotations

import json
from pathlib import Path

import click

from ..errors import BenchError

OUTPUT_DIR_HELP = "The output folder whose results store to read (default: run.output_dir of the configuration)."


def _store(output_dir: str | None):
    from ..config import load_config
    from ..history import Store, store_path

    folder = output_dir or load_config(None)["run.output_dir"]
    path = store_path(folder)
    if not path.is_file():
        raise BenchError(f"no results store in '{folder}' ({path.name}); run a plan or index old logs: bench history index {folder}")
    return Store(path)


def _check_options(since: str | None, plot_metric: str | None, tolerance: float | None) -> None:
    """Options that would otherwise be ignored (an empty one) or judge nothing (a NaN tolerance)."""
    for option, value in (("--since", since), ("--plot", plot_metric)):
        if value is not None and not value.strip():
            raise BenchError(f"expected a value for {option}, but got an empty one")
    if tolerance is not None and not 0.0 <= tolerance <= 100.0:  # a plan's drift tolerances have the same range
        raise BenchError(f"expected --tolerance in [0, 100] (a relative change: 0.1 is 10 %), but got {tolerance:g}")


@click.group(invoke_without_command=True)
@click.option("--dir", "output_dir", type=click.Path(file_okay=False), default=None, help=OUTPUT_DIR_HELP)
@click.option("--unit", default=None, help="Only this unit's runs (its serial number).")
@click.option("--profile", default=None, help="Only runs of this profile.")
@click.option("--since", default=None, metavar="DATE", help="Only runs started at or after DATE (ISO 8601).")
@click.option("--plot", "plot_metric", default=None, metavar="METRIC",
              help="Draw METRIC's trend per unit and its spread across units to a PNG.")
@click.option("--tolerance", type=float, default=None,
              help="Relative drift from a unit's first value that flags a run (default: the acceptance plan's).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@click.pass_context
def history(ctx, output_dir, unit, profile, since, plot_metric, tolerance, as_json) -> None:
    """The runs indexed in the output folder's results store, oldest first, with their verdicts and
    key metrics; a metric that drifted beyond its tolerance from the unit's first acceptance is flagged."""
    if ctx.invoked_subcommand is not None:
        return
    from ..history import drifts, parse_since
    from ..planfile import DEFAULT_DRIFT

    _check_options(since, plot_metric, tolerance)
    with _store(output_dir) as store:
        runs = store.runs(unit=unit, profile=profile, since=parse_since(since) if since else None)
    tolerances = dict(DEFAULT_DRIFT)
    if plot_metric:
        tolerances.setdefault(plot_metric, DEFAULT_DRIFT.get(plot_metric, 0.1))
    if tolerance is not None:
        tolerances = {k: tolerance for k in tolerances}
    flags = drifts(runs, tolerances)
    flagged = {(d.path, d.metric) for d in flags if d.flagged}
    png = None
    if plot_metric:
        png = _plot(runs, plot_metric, Path(output_dir or ".") / f"history_{plot_metric}.png")
    if as_json:
        click.echo(json.dumps({"runs": runs, "drift": [dict(unit=d.unit, path=d.path, metric=d.metric, baseline=d.baseline,
                                                            value=d.value, change=d.change, tolerance=d.tolerance,
                                                            flagged=d.flagged) for d in flags],
                               "plot": str(png) if png else None}))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{len(runs)} run(s)")
    for column in ("started", "unit", "plan · step", "profile", "controller", "verdict", "key metrics"):
        table.add_column(column)
    for run in runs:
        verdict = {1: "[green]PASS[/]", 0: "[red]FAIL[/]", None: f"[red]{run['end_cause']}[/]"}[run["passed"]]
        keys = []
        for name in sorted(tolerances):
            value = run["metrics"].get(name)
            if value is not None:
                mark = " [red]DRIFT[/]" if (run["path"], name) in flagged else ""
                keys.append(f"{name} {value:.4g}{mark}")
        plan = " · ".join(x for x in (run["plan"], run["step"]) if x) or "–"
        table.add_row((run["started"] or "?")[:19], run["unit_serial"] or "?", plan, run["profile"], run["controller"],
                      verdict, ", ".join(keys))
    console = Console()
    console.print(table)
    if png:
        console.print(f"plot: {png}")


@history.command("index")
@click.argument("folder", type=click.Path(exists=True, file_okay=False))
@click.option("--dir", "output_dir", type=click.Path(file_okay=False), default=None,
              help="The results store's folder (default: FOLDER itself).")
def index(folder: str, output_dir: str | None) -> None:
    """Index every MCAP log under FOLDER (runs made before the store existed, or copied in)."""
    from ..history import Store, index_folder, store_path

    with Store(store_path(output_dir or folder)) as store:
        added, known, problems = index_folder(folder, store)
    for problem in problems:
        click.echo(f"skipped {problem}", err=True)
    click.echo(f"indexed {added} run(s), {known} already there, {len(problems)} skipped: {store_path(output_dir or folder)}")


def _plot(runs: list[dict], metric: str, path: Path) -> Path:
    try:
        from matplotlib.figure import Figure
    except ImportError as err:
        raise BenchError(f"--plot needs matplotlib ({err}); install it: pip install 'ema-bench[figures]'") from err
    points: dict[str, list[tuple[int, float]]] = {}
    for i, run in enumerate(runs):
        value = run["metrics"].get(metric)
        if value is not None and run["end_cause"] == "complete":
            points.setdefault(run["unit_serial"] or "?", []).append((i, value))
    if not points:
        raise BenchError(f"no run in the selection measured '{metric}'; its runs' metrics are named as in bench report")
    fig = Figure(figsize=(10, 4.5), layout="constrained")
    trend, spread = fig.subplots(1, 2, width_ratios=(3, 1))
    for unit, xs in points.items():
        trend.plot([x for x, _ in xs], [y for _, y in xs], "o-", ms=4, label=unit)
    trend.set(xlabel="run (oldest first)", ylabel=metric, title=f"{metric}: trend per unit")
    trend.grid(alpha=0.3)
    trend.legend(fontsize=8)
    latest = [xs[-1][1] for xs in points.values()]
    spread.boxplot(latest)
    spread.plot([1] * len(latest), latest, "k.", ms=6)
    spread.set(title="latest value, across units", xticks=[])
    spread.grid(alpha=0.3)
    from ..outfiles import scratch_path

    with scratch_path(path, "--plot", suffix=Path(path).suffix) as scratch:  # whole or absent
        fig.savefig(scratch, dpi=100)
    return path
