"""The ``bench`` command: one module per subcommand, a shared context object, errors as one line."""

from __future__ import annotations

import sys

import click

from ..errors import USER_ERRORS

EXIT_PASSED, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_ABORTED = 0, 1, 2, 3
EXIT_INTERRUPTED = 130  # Ctrl-C outside a run (128 + SIGINT, as a shell reports it); nothing was moved


def one_line(text: str) -> str:
    """``text`` with every character that could break or reorder the line escaped (a user's bytes echoed back)."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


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
            click.echo(f"error: {one_line(str(err))}", err=True)
            ctx.exit(EXIT_BAD_INPUT)
        except KeyboardInterrupt:  # not a run (bench run's signals end it as an abort): a command or its import
            click.echo("error: interrupted (Ctrl-C)", err=True)
            ctx.exit(EXIT_INTERRUPTED)
        except click.UsageError as err:  # click's own four-line usage message, as one line
            where = err.ctx.command_path if err.ctx is not None else ctx.command_path
            message = " ".join(err.format_message().split())
            click.echo(f"error: {one_line(message)} (see '{where} --help')", err=True)
            ctx.exit(EXIT_BAD_INPUT)
        except OSError as err:
            # the last net: a file the operating system would not read or write (a read-only folder, a
            # full disk) is the OS's reason in one line, never a traceback; commands say more where they can
            if ctx.obj is not None and ctx.obj.debug:
                raise
            where = f"'{err.filename}': " if err.filename else ""
            click.echo(f"error: {one_line(where + str(err.strerror or err))}", err=True)
            ctx.exit(EXIT_BAD_INPUT)


@click.group(cls=BenchGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--debug", is_flag=True, help="Show tracebacks.")
@click.version_option(package_name="ema-bench")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """EMA Bench: run, record and judge test profiles on an electromechanical actuator."""
    ctx.obj = Context(debug)


def _register() -> None:
    from . import config_cmd, devices_cmd, history_cmd, logs, model_cmd, plan_cmd, profiles_cmd, replay, report_cmd, run, sim, sim_device

    for command in (sim.sim, run.run, profiles_cmd.profiles, config_cmd.config, devices_cmd.devices, logs.inspect,
                    logs.recover, report_cmd.report, report_cmd.compare, report_cmd.export, replay.replay,
                    sim_device.sim_device, model_cmd.validate, model_cmd.identify, history_cmd.history,
                    plan_cmd.plan):
        cli.add_command(command)
    from . import dbc_cmd

    cli.add_command(dbc_cmd.dbc)
    from . import sweep, tune
    cli.add_command(sweep.sweep)
    cli.add_command(tune.tune)


def _defer_asammdf() -> None:
    """Keep python-can's eager ``import asammdf`` (for its MF4 log format, which bench never uses) out of
    every command: with the mf4 extra installed it costs about 1.5 s of each start-up (python -X importtime,
    bench --help: 1.52 of 2.54 s). The sentinel makes python-can treat asammdf as absent;
    bench/mdf4.py takes it away before it imports asammdf itself for ``bench export --format mf4``. It has to
    run before the commands are imported, which import python-can (until the commands load lazily, issue 14)."""
    sys.modules.setdefault("asammdf", None)


_defer_asammdf()
_register()


def main() -> None:
    sys.exit(cli.main(standalone_mode=True))
