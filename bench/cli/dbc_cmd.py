"""``bench dbc c-source OUT/``: the firmware's C (pack/unpack and the protocol's constants) from the DBC."""

from __future__ import annotations


import click

from ..errors import BenchError
from . import EXIT_FAILED


@click.group()
def dbc() -> None:
    """The message catalogue (drivers/ema_bench.dbc) for other tools."""


@dbc.command("c-source")
@click.argument("out_dir", type=click.Path(file_okay=False))
@click.option("--check", is_flag=True, help="Write nothing; exit 1 if a file in OUT_DIR is missing or out of date.")
def c_source(out_dir: str, check: bool) -> None:
    """Write ema_bench.h and ema_bench.c (cantools' C source generator) and ema_bench_protocol.h (IDs, enumerations,
    parameter indices, protocol version) into OUT_DIR. Build outputs: generate them, do not edit them."""
    from .. import dbc_c

    if check:
        stale = dbc_c.stale(out_dir)
        if stale:
            click.echo(f"error: out of date with drivers/ema_bench.dbc: {', '.join(stale)} in {out_dir};"
                       f" run: bench dbc c-source {out_dir}", err=True)
            raise SystemExit(EXIT_FAILED)
        click.echo(f"{out_dir}: up to date")
        return
    try:
        paths = dbc_c.write(out_dir)
    except OSError as err:
        raise BenchError(f"cannot write into '{out_dir}': {err.strerror or err}") from err
    click.echo(", ".join(str(p) for p in paths))
