"""``bench profiles list|show|check``: the built-in profiles, one in full, and a file checked with its envelope."""

from __future__ import annotations

import json

import click

from profiles import envelope, model
from sim_backend.params import SimParams, parse_assignments

from .run import config_options, resolve_config


@click.group("profiles")
def profiles() -> None:
    """Test profiles: the built-in ones, and checking your own."""


@profiles.command("list")
def list_() -> None:
    """The built-in profiles."""
    for name in model.builtin_names():
        p = model.load(name)
        click.echo(f"{name:10s} {p.duration_s:6.1f} s  {p.reference.kind:9s} load {p.load.kind:8s}  {p.description}")


@profiles.command("show")
@click.argument("name")
def show(name: str) -> None:
    """Print a profile's TOML (a built-in name or a file)."""
    click.echo(model.read_text(model.resolve(name)), nl=False)


@profiles.command("check")
@click.argument("file")
@config_options
@click.option("--set", "assignments", multiple=True, metavar="NAME=VALUE", help="Override a parameter of the drive model.")
@click.option("--json", "as_json", is_flag=True)
def check(file: str, config_path, backend, ema_transport, load_transport, assignments, as_json: bool) -> None:
    """Validate a profile and run the envelope check against the bench's limits (exit 1 if it would be refused)."""
    from ..runner import actuator_of
    from ..scope import spec_of

    prof = model.load(file)
    spec_of(prof)  # a [scope] the DSP cannot hold is as invalid as a bad key
    cfg = resolve_config(config_path, backend, ema_transport, load_transport)
    params = SimParams().with_overrides(parse_assignments(assignments))
    prediction, violations = envelope.check(prof, actuator_of(params), cfg.limits)
    instants, windowed = envelope.grid(prof)
    where = "windows where the reference can peak" if windowed else "the whole run"
    if as_json:
        click.echo(json.dumps({"profile": prof.name, "prediction": envelope.describe(prediction),
                               "violations": [v.message() for v in violations], "ok": not violations,
                               "grid_points": int(instants.size), "windowed": windowed}))
    else:
        click.echo(f"{prof.name}: valid profile ({prof.duration_s:g} s, {prof.reference.kind}, load {prof.load.kind})")
        if prof.scope:
            click.echo(f"  scope: {spec_of(prof).describe()}")
        click.echo(f"  envelope evaluated at {instants.size} instants over {where}")
        for key, value in envelope.describe(prediction).items():
            click.echo(f"  predicted {key} = {value:.4g}")
        for v in violations:
            click.echo(f"  REFUSED: {v.message()}")
        if not violations:
            click.echo("  within the envelope and the bench's limits")
    if violations:
        raise SystemExit(1)
