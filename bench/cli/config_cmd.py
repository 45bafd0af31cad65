"""``bench config show``: the configuration in force and where each value came from."""

from __future__ import annotations

import click

from ..config import SCHEMA
from .run import config_options, resolve_config


@click.group("config")
def config() -> None:
    """The bench configuration (bench.toml, environment, options)."""


@config.command("show")
@config_options
@click.option("--toml", "as_toml", is_flag=True, help="Print it as a bench.toml instead.")
def show(config_path, backend, ema_transport, load_transport, as_toml: bool) -> None:
    """Print every configuration value, and where it came from."""
    cfg = resolve_config(config_path, backend, ema_transport, load_transport)
    if as_toml:
        click.echo(cfg.as_toml(), nl=False)
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title="bench configuration")
    for col in ("key", "value", "from", "meaning"):
        table.add_column(col)
    for key, value in cfg.values.items():
        table.add_row(key, repr(value) if isinstance(value, str) else str(value), cfg.sources[key], SCHEMA[key][2])
    Console().print(table)
