"""The ``bench`` command: one module per subcommand, a shared context object, errors as one line."""

from __future__ import annotations

import sys

import click

from ..errors import USER_ERRORS

EXIT_PASSED, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_ABORTED = 0, 1, 2, 3


class Context:
    def __init__(self, debug: bool):
        self.debug = debug


class BenchGroup(click.Group):
    """Turns the known user errors into one line on stderr and exit code 2, unless --debug."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except USER_ERRORS as err:
            if ctx.obj is not None and ctx.obj.debug:
                raise
            click.echo(f"error: {err}", err=True)
            ctx.exit(EXIT_BAD_INPUT)


@click.group(cls=BenchGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--debug", is_flag=True, help="Show tracebacks.")
@click.version_option(package_name="ema-bench")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """EMA Bench: run, record and judge test profiles on an electromechanical actuator."""
    ctx.obj = Context(debug)


def _register() -> None:
    from . import config_cmd, devices_cmd, logs, profiles_cmd, replay, report_cmd, run, sim, sim_device

    for command in (sim.sim, run.run, profiles_cmd.profiles, config_cmd.config, devices_cmd.devices, logs.inspect,
                    logs.recover, report_cmd.report, report_cmd.compare, report_cmd.export, replay.replay,
                    sim_device.sim_device):
        cli.add_command(command)
    from . import dbc_cmd

    cli.add_command(dbc_cmd.dbc)


_register()


def main() -> None:
    sys.exit(cli.main(standalone_mode=True))
