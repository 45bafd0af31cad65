"""The ``bench`` command: one module per subcommand, a shared context object, errors as one line.

The subcommands load lazily: ``bench --help`` and ``import bench.cli`` import click and the error
classes only, and a command's module (with numba, cantools, python-can, mcap, ...) is imported when
that command runs or shows its own help (tests/test_imports.py keeps it so).
"""

from __future__ import annotations

import gc
import importlib
import sys

import click
from click.utils import make_default_short_help

from .. import blas_probe, numba_trim
from ..errors import BenchError, user_errors

EXIT_PASSED, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_ABORTED = 0, 1, 2, 3
EXIT_INTERRUPTED = 130  # Ctrl-C outside a run (128 + SIGINT, as a shell reports it); nothing was moved

# name: (module in bench.cli, the click command in it, the one-line summary `bench --help` lists).
# The summary is the command's own short help, so that listing the commands imports none of them;
# tests/test_imports.py holds each summary equal to the command's docstring.
COMMANDS: dict[str, tuple[str, str, str]] = {
    "sim": ("sim", "sim", "Simulate PROFILE (a built-in name or a TOML file) and print its metrics with PASS/FAIL."),
    "run": ("run", "run", "Run PROFILE (a built-in name or a TOML file): connect, configure with readback, arm, start,"
            " monitor, stop safe; record everything to one MCAP file and judge the metrics."),
    "profiles": ("profiles_cmd", "profiles", "Test profiles: the built-in ones, and checking your own."),
    "config": ("config_cmd", "config", "The bench configuration (bench.toml, environment, options)."),
    "devices": ("devices_cmd", "devices", "List CAN interfaces (python-can) and serial ports (pyserial); ping the"
                " configured EMA and load simulator."),
    "inspect": ("logs", "inspect", "Channels, message counts, duration, metadata, dropped samples and the end cause"
                " of a run's log."),
    "recover": ("logs", "recover", "Write a complete, indexed copy of a run's log whose writer was killed."),
    "report": ("report_cmd", "report", "Metrics recomputed from the log with PASS/FAIL, figures (tracking, error,"
               " currents, phase plane; a Bode plot and the -3 dB bandwidth for a chirp; the backlash loop and its"
               " width for a triangle), and one self-contained HTML file."),
    "compare": ("report_cmd", "compare", "Overlaid figures and a metrics table with deltas against the first run"
                " (e.g. PID against CNFTSMC)."),
    "export": ("report_cmd", "export", "The raw frames for CAN tools (BLF, ASC: python-can's writers), the telemetry"
               " for spreadsheets (CSV), or both for measurement tools (MF4: ASAM MDF4 channel groups with units and"
               " a CAN bus log, with asammdf)."),
    "replay": ("replay", "replay", "Send a recorded run to Rerun: the same entities, timeline and blueprint as the"
               " live stream."),
    "sim-device": ("sim_device", "sim_device", "Run the virtual devices until Ctrl-C or SIGTERM."),
    "validate": ("model_cmd", "validate", "Re-simulate the run from its log (profile, the DSP's parameters as read"
                 " back, the load simulator's measured torque) and overlay model and measurement: residuals and"
                 " their RMS per signal, where the two part, the metrics side by side; PNGs and one HTML file."),
    "identify": ("model_cmd", "identify", "Fit plant parameters to one or more runs by least squares on the"
                 " residuals of their re-simulation."),
    "history": ("history_cmd", "history", "The runs indexed in the output folder's results store, oldest first, with"
                " their verdicts and key metrics; a metric that drifted beyond its tolerance from the unit's first"
                " acceptance is flagged."),
    "plan": ("plan_cmd", "plan", "Run PLAN (a built-in name: acceptance, quick; or a TOML file) on one unit: every"
             " step through bench run, one MCAP each in the plan run's folder, one report (plan.html, plan.json),"
             " every run in the results store."),
    "dbc": ("dbc_cmd", "dbc", "The message catalogue (drivers/ema_bench.dbc) for other tools."),
    "sweep": ("sweep", "sweep", "Run a study (grid, random, Latin hypercube or Monte Carlo over any --set name and"
              " the profile's fields, profiles x controllers) as bench sim runs into one Parquet table; or report on"
              " a table."),
    "tune": ("tune", "tune", "Search STUDY.toml's [parameters] (gains, structural options) with Optuna (TPE or"
             " CMA-ES) for the best [tune] objective under its constraints."),
}


def one_line(text: str) -> str:
    """``text`` with every character that could break or reorder the line escaped (a user's bytes echoed back)."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class Context:
    def __init__(self, debug: bool):
        self.debug = debug


class BenchGroup(click.Group):
    """Loads a subcommand's module when the subcommand is used (click's "lazy loading subcommands"),
    and turns the known user errors into one line on stderr and exit code 2, unless --debug."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted({*COMMANDS, *self.commands})

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name in self.commands or cmd_name not in COMMANDS:
            return self.commands.get(cmd_name)
        module, attr, _ = COMMANDS[cmd_name]
        try:
            command = getattr(importlib.import_module(f"{__name__}.{module}"), attr)
        except ImportError as err:  # a missing optional package disables this command, not the CLI
            raise BenchError(f"'bench {cmd_name}' cannot load: {err}; install what it names"
                             " (pip install -e '.[test,figures]' installs everything)") from err
        self.add_command(command, cmd_name)
        return command

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        """The list of commands from their summaries, so that ``bench --help`` imports none of them."""
        names = self.list_commands(ctx)
        if not names:
            return
        limit = formatter.width - 6 - max(len(name) for name in names)
        rows = []
        for name in names:
            if name in COMMANDS:
                rows.append((name, make_default_short_help(COMMANDS[name][2], limit)))
            elif not self.commands[name].hidden:
                rows.append((name, self.commands[name].get_short_help_str(limit)))
        with formatter.section("Commands"):
            formatter.write_dl(rows)

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except user_errors() as err:  # evaluated as an error is matched: the simulator's, once imported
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


def _defer_asammdf() -> None:
    """Keep python-can's eager ``import asammdf`` (for its MF4 log format, which bench never uses) out of
    every command: with the mf4 extra installed it costs about 1.5 s of each start-up (python -X importtime,
    bench --help: 1.52 of 2.54 s). The sentinel makes python-can treat asammdf as absent;
    bench/mdf4.py takes it away before it imports asammdf itself for ``bench export --format mf4``. It has to
    be set before any command's module is imported (they import python-can), so it is set here, at the
    CLI's import, which costs nothing."""
    sys.modules.setdefault("asammdf", None)


_defer_asammdf()
blas_probe.install()  # numba's BLAS probe without scipy.linalg, for every command that loads a kernel
numba_trim.install()  # and its set-up without PyYAML, cffi and the entry-point scan, when it could not use them


def main() -> None:
    try:
        cli.main(standalone_mode=True)
    finally:
        # The interpreter's last collection walks every object the command made (numba's types and compiled
        # kernels above all): 0.25-0.3 s of a `bench run`'s exit (benchmarks/startup_phases.py). Frozen, they
        # are skipped; reference counting still frees them, and the atexit handlers still run.
        gc.freeze()
