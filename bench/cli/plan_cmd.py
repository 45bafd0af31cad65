"""``bench plan PLAN --unit SERIAL``: an acceptance procedure for one unit, one report, indexed in the history."""

from __future__ import annotations

import json
import sys

import click

from ..errors import BenchError
from . import EXIT_ABORTED, EXIT_FAILED, EXIT_PASSED


@click.command()
@click.argument("plan_name", metavar="PLAN")
@click.option("--unit", "serial", default=None, help="The unit's serial number (asked for on a terminal if not given).")
@click.option("--part-number", default=None, help="The unit's part number (default: the plan's).")
@click.option("--batch", default=None, help="The unit's production batch.")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None, help="bench.toml to use.")
@click.option("--backend", type=click.Choice(["simulation", "hardware"]), default=None, help="Override backend.kind.")
@click.option("--realtime/--fast", default=None, help="Simulation: pace the virtual devices to the wall clock, or not.")
@click.option("--rig", "rig_assignments", multiple=True, metavar="NAME=VALUE",
              help="Simulation only: the simulated unit's hardware (as bench run --rig).")
@click.option("--output-dir", type=click.Path(file_okay=False), default=None, help="Override run.output_dir.")
@click.option("--operator", default=None, help="Override run.operator.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object: the plan run's report.")
def plan(plan_name, serial, part_number, batch, config_path, backend, realtime, rig_assignments, output_dir, operator,
         as_json) -> None:
    """Run PLAN (a built-in name: acceptance, quick; or a TOML file) on one unit: every step through
    bench run, one MCAP each in the plan run's folder, one report (plan.html, plan.json), every run in the
    results store. Exit 0 if every step passed, 1 if one failed, 2 for bad input (nothing moved), 3 if a
    step was aborted or the plan was interrupted."""
    from ..config import load_config
    from ..plan import execute
    from ..plan_report import as_json as report_json, devices_of, unit_drift, write
    from ..planfile import load
    from ..history import store_path

    p = load(plan_name)
    if not serial:
        if not sys.stdin.isatty():
            raise BenchError("the unit's serial number is missing: give it with --unit SERIAL (no terminal to ask on)")
        serial = click.prompt("unit serial number").strip()
    config = load_config(config_path, overrides={"backend.kind": backend, "run.output_dir": output_dir,
                                                 "run.operator": operator})
    if rig_assignments and not config.simulation:
        raise BenchError("--rig is for the simulation backend only: on the bench the hardware is what it is")
    if rig_assignments:  # checked here, before the first step, as bench run would check it at each
        from sim_backend.params import SimParams, parse_assignments

        SimParams().with_overrides(parse_assignments(rig_assignments))
    p = p.with_unit(serial=serial, part_number=part_number, batch=batch)
    from profiles.model import check_name

    for key, value in p.unit.items():
        check_name(value, f"the unit's {key}")
    run_args = []
    if config_path:
        run_args += ["--config", config_path]
    if backend:
        run_args += ["--backend", backend]
    if realtime is not None:
        run_args += ["--realtime" if realtime else "--fast"]
    run_args += [f"--rig={a}" for a in rig_assignments]
    run_args += ["--operator", config.operator]
    say = (lambda text: None) if as_json else (lambda text: click.echo(text, err=True))
    pr = execute(p, config["run.output_dir"], config.operator, run_args, on_event=say)
    data = report_json(pr, unit_drift(pr, store_path(config["run.output_dir"])), devices_of(pr))
    page = write(pr, data)
    if as_json:
        click.echo(json.dumps({**data, "html": str(page)}))
    else:
        verdict = "PASSED" if pr.passed else "FAILED"
        click.echo(f"plan {p.name} on {p.unit['serial']}: {verdict}" + (f", stopped at {pr.stopped_at}" if pr.stopped_at else ""))
        for d in data["drift"]:
            if d["flagged"]:
                click.echo(f"  DRIFT {d['metric']}: {d['baseline']:.4g} -> {d['value']:.4g} ({100 * d['change']:+.1f} %,"
                           f" tolerance ±{100 * d['tolerance']:.0f} %)")
        click.echo(f"report: {page}")
    if pr.signal_name or any(s.status == "aborted" for s in pr.steps):
        raise SystemExit(EXIT_ABORTED)
    raise SystemExit(EXIT_PASSED if pr.passed else EXIT_FAILED)
