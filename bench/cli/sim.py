"""``bench sim PROFILE``: run the plant and controller directly, with no transport, and judge the metrics."""

from __future__ import annotations

import json

import click

from profiles import model
from sim_backend.engine import CONTROLLERS
from sim_backend.params import SimParams, parse_assignments

from ..errors import BenchError
from ..paramfile import overrides
from ..simrun import DEFAULT_SAMPLE_RATE_HZ, SimOutcome, run_profile


def print_table(outcome: SimOutcome) -> None:
    from rich.console import Console

    from ..console import metrics_table

    console = Console()
    title = f"{outcome.profile.name} · {outcome.controller} · {outcome.profile.duration_s:g} s simulated"
    console.print(metrics_table(title, outcome.metrics, outcome.verdicts))
    verdict = "[green]PASSED[/]" if outcome.passed else "[red]FAILED[/]"
    console.print(f"{verdict}  (wall time {outcome.wall_time_s:.3f} s)")


@click.command()
@click.argument("profile")
@click.option("--controller", type=click.Choice(CONTROLLERS), help="Override the profile's controller.")
@click.option("--set", "assignments", multiple=True, metavar="NAME=VALUE", help="Override a parameter (repeatable).")
@click.option("--params", "params_file", type=click.Path(dir_okay=False), default=None,
              help="A parameter file (TOML [set] table, as bench identify writes); --set wins over it.")
@click.option("--duration", type=float, help="Simulated time in seconds (default: the profile's).")
@click.option("--sample-rate-hz", type=float, default=DEFAULT_SAMPLE_RATE_HZ, show_default=True,
              help="Logged samples per second (the bench's telemetry rate; up to the 10 kHz current loop).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of the table.")
@click.option("--save", type=click.Path(dir_okay=False, writable=True), help="Save the logged signals to FILE.npz.")
def sim(profile: str, controller: str | None, assignments: tuple[str, ...], params_file: str | None,
        duration: float | None, sample_rate_hz: float, as_json: bool, save: str | None) -> None:
    """Simulate PROFILE (a built-in name or a TOML file) and print its metrics with PASS/FAIL."""
    prof = model.load(profile)
    if duration is not None:
        prof = prof.with_duration(duration)
    params = SimParams().with_overrides(overrides(params_file, parse_assignments(assignments)))
    outcome = run_profile(prof, params, controller, sample_rate_hz, announce=lambda text: click.echo(text, err=True))
    if save:
        save = save if save.endswith(".npz") else save + ".npz"  # numpy would append it silently
        try:
            from drivers.ema import controller_terms

            # the file says what the controller's two terms are (s1_rad, ...), as the run's log does
            terms = dict(zip(("ctrl_a", "ctrl_b"), controller_terms(outcome.result.controller)))
            outcome.result.save_npz(save, names=terms)
        except OSError as err:
            raise BenchError(f"cannot write '{save}': {err.strerror or err}; choose a writable path for --save") from err
    if as_json:
        click.echo(json.dumps(outcome.as_json()))
    else:
        print_table(outcome)
        if save:
            click.echo(f"signals saved to {save}")
    raise SystemExit(0 if outcome.passed else 1)
