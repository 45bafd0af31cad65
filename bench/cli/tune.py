"""``bench tune STUDY.toml``: Optuna over a study's parameters; the best point as a parameter file."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from . import EXIT_FAILED, EXIT_PASSED
from .sweep import Progress, default_out, stopping_as_abort


@click.command()
@click.argument("study_file", metavar="STUDY.toml", type=click.Path(dir_okay=False))
@click.option("--out", type=click.Path(dir_okay=False), default=None,
              help="The Parquet table of every trial's runs (default: STUDY_trials.parquet beside the study).")
@click.option("--best", "best_file", type=click.Path(dir_okay=False), default=None,
              help="Where the best point goes, a TOML file for bench sim --params (default: STUDY_best.toml).")
@click.option("--force", is_flag=True, help="Replace an existing table.")
@click.option("--resume", is_flag=True, help="Go on with a search kept in --storage, adding its trials to the table.")
@click.option("--workers", type=int, default=None, help="Local worker processes (default: one per core; 0: in this process, for a debugger or profiler).")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT", help="Run the trials on this Dask scheduler.")
@click.option("--storage", default=None, metavar="URL",
              help="Optuna storage (e.g. sqlite:///tune.db) so several bench tune processes share one search.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON summary object.")
def tune(study_file: str, out: str | None, best_file: str | None, force: bool, resume: bool, workers: int | None,
         scheduler: str | None, storage: str | None, as_json: bool) -> None:
    """Search STUDY.toml's [parameters] (gains, structural options) with Optuna (TPE or CMA-ES) for the
    best [tune] objective under its constraints. Prints the best point as TOML with its metrics beside
    the baselines'. Exit 0: a feasible point was found; 1: none met the constraints; 2: bad input; 3: interrupted."""
    import dataclasses

    from ..study import executors, model
    from ..study.tune import run_tune
    from ..study.tunespec import parse

    study = model.load(study_file)
    spec = parse(study)
    if storage:
        spec = dataclasses.replace(spec, storage=storage)
    from ..outfiles import check_writable, write_text

    executor = executors.executor_for(scheduler, workers)
    path = default_out(study_file, out, "_trials")
    best_path = Path(best_file) if best_file else Path(study_file).with_name(Path(study_file).stem + "_best.toml")
    check_writable(best_path, "--best")  # before the search, not after it
    progress = Progress()
    with stopping_as_abort(progress, f"the finished trials are in {path}"):
        result = run_tune(study, spec, path, executor, force, resume, progress)
    best = result.best
    text = None
    if best is not None:
        text = best_toml(study, spec, best, len(result.trials))
        write_text(best_path, text, "--best")
    if as_json:
        click.echo(json.dumps(summary(study, result, best, best_path if best else None, path)))
    else:
        _print(study, result, best, best_path, path, text)
    sys.exit(EXIT_PASSED if best is not None else EXIT_FAILED)


def best_toml(study, spec, best, n_trials: int) -> str:
    """A parameter file (bench/paramfile.py's [set] table): the study's fixed values and the tuned ones."""
    from profiles import toml_out as tomlout

    header = (f"bench tune {study.path}: trial {best.number} of {n_trials}, objective {best.objective:.6g}\n"
              f"controller {spec.controller}; use: bench sim PROFILE --controller {spec.controller} --params THIS.toml")
    return tomlout.dumps({"set": {**study.fixed, **best.values}}, header)


def _metrics(row: dict) -> dict:
    return {k[len("metric."):]: v for k, v in row.items() if k.startswith("metric.") and v is not None}


def summary(study, result, best, best_path, table_path) -> dict:
    return {"study": study.name, "table": str(table_path), "trials": len(result.trials),
            "feasible": sum(t.feasible for t in result.trials),
            "best": None if best is None else {"trial": best.number, "objective": best.objective, "values": best.values,
                                               "params_file": str(best_path),
                                               "metrics": {p: _metrics(r) for p, r in best.rows.items()}},
            "baselines": {n: {p: _metrics(r) for p, r in rows.items()} for n, rows in result.baselines.items()}}


def _print(study, result, best, best_path: Path, table_path: Path, text: str | None) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    n_ok = sum(t.feasible for t in result.trials)
    console.print(f"{study.name}: {len(result.trials)} trials, {n_ok} met every constraint · table {table_path}")
    if best is None:
        console.print("[red]no trial met the constraints[/]: widen the ranges or relax the constraints")
        return
    console.print(f"best: trial {best.number}, objective {best.objective:.6g}, written to {best_path}\n")
    console.print(text, markup=False, highlight=False)
    table = Table(title="best beside the baselines")
    for col in ["profile", "metric", "best", *result.baselines]:
        table.add_column(col, justify="left" if col in ("profile", "metric") else "right")
    for prof, row in best.rows.items():
        for metric, value in _metrics(row).items():
            base = [_metrics(rows[prof]).get(metric) for rows in result.baselines.values()]
            table.add_row(prof, metric, f"{value:.4g}", *("n/a" if b is None else f"{b:.4g}" for b in base))
    console.print(table)
