"""``bench validate`` and ``bench identify``: the simulation model held against recorded runs."""

from __future__ import annotations

import json
from pathlib import Path

import click

from sim_backend.params import SimParams, parse_assignments

from ..errors import BenchError
from .report_cmd import _need_matplotlib


def _plant_overrides(params_file: str | None, assignments: tuple[str, ...]) -> dict[str, float]:
    from ..paramfile import overrides

    values = overrides(params_file, parse_assignments(assignments))
    checked = SimParams().with_overrides(values)  # names and values checked as --set's are, one line if wrong
    return {k: getattr(checked, k) for k in values}  # as parsed: a number as a number, an option by its name


@click.command()
@click.argument("path", type=click.Path(dir_okay=False))
@click.option("--params", "params_file", type=click.Path(dir_okay=False), default=None,
              help="A parameter file (bench identify's TOML): the plant model's values.")
@click.option("--set", "assignments", multiple=True, metavar="NAME=VALUE", help="A plant model value (repeatable).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="Folder for the PNGs and the HTML file (default: beside the log).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object with the residuals.")
def validate(path: str, params_file: str | None, assignments: tuple[str, ...], out_dir: str | None, as_json: bool) -> None:
    """Re-simulate the run from its log (profile, the DSP's parameters as read back, the load simulator's
    measured torque) and overlay model and measurement: residuals and their RMS per signal, where the
    two part, the metrics side by side; PNGs and one HTML file."""
    _need_matplotlib()
    from ..rundata import load_run
    from ..validate import validate as run_validation, write_validation

    plant = _plant_overrides(params_file, assignments)
    v = run_validation(load_run(path), plant)
    folder = Path(out_dir) if out_dir else Path(path).parent
    try:
        pngs, page = write_validation(v, folder)
    except OSError as err:
        from .report_cmd import _cannot_write

        raise _cannot_write(err, folder, "--out") from err
    if as_json:
        click.echo(json.dumps({**v.as_json(), "html": str(page), "figures": [str(p) for p in pngs]}))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"model against run · {v.run.label}")
    for column in ("signal", "RMS residual", "measured σ", "RMS / σ", "parts at"):
        table.add_column(column, justify="left" if column == "signal" else "right")
    for f in v.fits:
        table.add_row(f"{f.label}, {f.unit}", f"{f.rms_residual:.4g}", f"{f.spread:.4g}", f"{f.relative:.3g}",
                      "never" if f.parting_time_s is None else f"{f.parting_time_s:.3f} s")
    console = Console()
    console.print(table)
    for note in v.notes:
        console.print(note)
    console.print(f"report: {page}")


@click.command()
@click.argument("paths", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--fit", "fit_names", default=None, metavar="NAME,...",
              help="Plant parameters to fit (default: k_T, alpha, J, J_s, B, B_s, R, L).")
@click.option("--friction", is_flag=True, help="Also fit a Coulomb friction at the motor shaft (friction_coulomb_nm).")
@click.option("--params", "params_file", type=click.Path(dir_okay=False), default=None,
              help="Start from these values (a parameter file) instead of the DSP's.")
@click.option("--out", "out_path", type=click.Path(dir_okay=False), default="identified.toml", show_default=True,
              help="Where to write the parameter file of the identified values.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def identify(paths: tuple[str, ...], fit_names: str | None, friction: bool, params_file: str | None, out_path: str,
             as_json: bool) -> None:
    """Fit plant parameters to one or more runs by least squares on the residuals of their re-simulation.
    Prints each value with its 95 % interval, which ones the data could not identify (and what would),
    the residuals before and after; writes a parameter file for bench sim, run and validate (--params)."""
    from ..identify import DEFAULT_FIT, FRICTION, NEEDS, identify as fit, write_toml
    from ..rundata import load_run
    from .run import software_version

    names = [n.strip() for n in fit_names.split(",") if n.strip()] if fit_names else list(DEFAULT_FIT)
    if friction and FRICTION not in names:
        names.append(FRICTION)
    start = _plant_overrides(params_file, ())
    result = fit([load_run(p) for p in paths], names, {k: v for k, v in start.items() if k in names})
    try:
        write_toml(result, out_path, software_version())
    except OSError as err:
        raise BenchError(f"cannot write '{out_path}': {err.strerror or err}; choose a writable path with --out") from err
    if as_json:
        click.echo(json.dumps({**result.as_json(), "params_file": out_path}))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"identified from {len(paths)} run(s) · {result.evaluations} simulations · {result.wall_time_s:.1f} s")
    for column in ("parameter", "start", "value", "± 95 %", "status"):
        table.add_column(column, justify="left" if column in ("parameter", "status") else "right")
    colour = {"identified": "green", "poorly identified": "yellow", "not identifiable": "red"}
    for e in result.estimates:
        table.add_row(e.name, f"{e.start:.4g}", f"{e.value:.4g}", "–" if e.ci95 is None else f"{e.ci95:.2g}",
                      f"[{colour[e.status]}]{e.status}[/]")
    console = Console()
    console.print(table)
    for label in result.runs:
        before, after = result.rms_before[label], result.rms_after[label]
        console.print(f"{label}: residual RMS / σ before → after: " +
                      ", ".join(f"{k} {before[k]:.3g} → {after[k]:.3g}" for k in before))
    for e in result.estimates:
        if e.status != "identified":
            console.print(f"{e.name} is {e.status}: it needs {NEEDS[e.name]}")
    for note in result.notes:
        if "not identifiable" not in note:
            console.print(note)
    console.print(f"parameter file: {out_path}")
