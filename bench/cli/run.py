"""``bench run PROFILE``: a safe, fully recorded, judged test run on the bench or the simulation backend."""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import functools
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import click

from drivers.dsp_params import DspParams, parse_assignments
from drivers.resources import TransportSpec
from profiles import model
from profiles.model import CONTROLLERS

from .. import priority
from ..config import BenchConfig, load_config
from ..device_process import start as start_devices
from ..errors import BenchError
from ..paramfile import overrides
from ..signals import Interrupted, StopSignals
from . import EXIT_ABORTED, EXIT_FAILED, EXIT_PASSED
from .options import transport_options


def git_commit_started():
    """The commit this code is (``-dirty`` with changes), from two git commands started now: the answer, taken
    later, is the returned callable's (``bench run`` lets them run while it prepares the run)."""
    root = Path(__file__).resolve().parents[2]
    try:
        out, dirty = (subprocess.Popen(["git", "-C", str(root), *args], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                       stderr=subprocess.DEVNULL, text=True)
                      for args in (("rev-parse", "HEAD"), ("status", "--porcelain", "--untracked-files=no")))
    except OSError:
        return lambda: "unknown"

    known: list[str] = []

    def answer() -> str:
        if not known:
            try:
                head, changes = out.communicate(timeout=5)[0], dirty.communicate(timeout=5)[0]
                known.append("unknown" if out.returncode != 0 else head.strip() + ("-dirty" if changes.strip() else ""))
            except subprocess.SubprocessError:
                out.kill()
                dirty.kill()
                known.append("unknown")
        return known[0]

    return answer


def software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ema-bench")
    except PackageNotFoundError:
        return "unknown"


def transport_overrides(prefix: str, spec: TransportSpec | None) -> dict:
    if spec is None:
        return {}
    keys = {"transport": spec.kind, "interface": spec.interface, "channel": spec.channel, "bitrate": spec.bitrate,
            "fd": spec.fd, "port": spec.port, "baudrate": spec.baudrate}
    return {f"{prefix}.{k}": v for k, v in keys.items()}


def config_options(func):
    """--config, --backend and the transports: shared by the commands that reach the devices."""
    func = transport_options("load", "load simulator")(func)
    func = transport_options("ema", "EMA")(func)
    func = click.option("--backend", type=click.Choice(["simulation", "hardware"]), default=None,
                        help="Override backend.kind.")(func)
    func = click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
                        help="bench.toml to use (default: ./bench.toml if present, else the built-in simulation bench).")(func)
    return func


def resolve_config(config_path, backend, ema_transport, load_transport, **more) -> BenchConfig:
    overrides = {"backend.kind": backend, **transport_overrides("ema", ema_transport),
                 **transport_overrides("load_sim", load_transport), **more}
    return load_config(config_path, overrides=overrides)


def run_path(config: BenchConfig, profile: str, controller: str) -> Path:
    """The run's log: always a file directly in run.output_dir, whatever the profile is called."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S-%f")[:-3]
    folder = Path(config["run.output_dir"])
    path = folder / f"{stamp}_{model.file_stem(profile)}_{model.file_stem(controller)}.mcap"
    if path.parent != folder:  # file_stem makes one path component; this keeps it so
        raise BenchError(f"the log path {str(path)!r} would leave {str(folder)!r}")
    return path


def stop_signals(command):
    """SIGINT, SIGTERM and SIGHUP end the command as an abort (exit 3, one line); the runner finishes
    a run they interrupt (bench/signals.py). ``command`` gets the handlers as ``signals``."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        with StopSignals() as signals:
            try:
                return command(*args, signals=signals, **kwargs)
            except Interrupted as err:
                _say_aborted(f"{err.describe()} before the devices were started; nothing moved")
                raise SystemExit(EXIT_ABORTED) from None
    return wrapper


def reaping(command):
    """``command`` gets ``reap``: an ExitStack closed once the command has returned or raised (its SystemExit
    too), for what may end while the run is indexed and reported (the devices' process)."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        with contextlib.ExitStack() as reap:
            return command(*args, reap=reap, **kwargs)
    return wrapper


def _say_aborted(text: str) -> None:
    """The one line of an abort, on stderr; a hung-up terminal (SIGHUP) must not turn it into a traceback."""
    try:
        click.echo(f"aborted: {text}", err=True)
        sys.stdout.flush()
    except OSError:
        _silence_output()


def _silence_output() -> None:
    """stdout and stderr to /dev/null: the terminal is gone, and flushing into it at exit would fail."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    for fd in (1, 2):
        os.dup2(devnull, fd)
    os.close(devnull)


@click.command()
@click.argument("profile")
@click.option("--controller", type=click.Choice(CONTROLLERS), help="Override the profile's controller.")
@click.option("--set", "assignments", multiple=True, metavar="NAME=VALUE",
              help="Override a parameter (repeatable): uploaded to the DSP; in simulation also the simulated hardware.")
@click.option("--params", "params_file", type=click.Path(dir_okay=False), default=None,
              help="A parameter file (TOML [set] table, as bench identify writes), applied as --set; --set wins.")
@click.option("--rig", "rig_assignments", multiple=True, metavar="NAME=VALUE",
              help="Simulation only: the simulated hardware differs from what the DSP is told (repeatable), to"
                   " rehearse a model that is wrong, as on a real bench.")
@click.option("--duration", type=float, help="Run length in seconds (default: the profile's).")
@config_options
@click.option("--realtime/--fast", default=None, help="Simulation: pace the virtual devices to the wall clock, or not.")
@click.option("--output-dir", type=click.Path(file_okay=False), default=None, help="Override run.output_dir.")
@click.option("--operator", default=None, help="Override run.operator.")
@click.option("--unit", "unit_fields", multiple=True, metavar="KEY=VALUE",
              help="The unit under test, recorded in the log and the history: serial=..., part_number=..., batch=...")
@click.option("--force-envelope", is_flag=True, help="Simulation only: run a profile the envelope check refuses.")
@click.option("--rerun", "rerun_spec", default="off", show_default=True, metavar="MODE",
              help="Live view: spawn | serve[:PORT] (on 127.0.0.1) | connect:URL | save:FILE.rrd | off.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (bench sim's, plus mcap and end_cause).")
@click.option("--inject", "inject_path", type=click.Path(dir_okay=False), default=None, metavar="PLAN.toml",
              help="Simulation only: carry out a fault plan on the virtual devices (docs/RELIABILITY.md).")
@click.option("--scope", "scope_spec", default=None, metavar="SPEC",
              help="The DSP's capture buffer at the current-loop rate, uploaded after the run (replaces the profile's"
                   " [scope]): e.g. channels=i_q_a+u_q_v,length_samples=4096,trigger=fault,pretrigger_samples=2048."
                   " Keys: channels, length_samples, pretrigger_samples, decimation, trigger (start|time|rising|"
                   "falling|fault), trigger_channel, trigger_level, trigger_time_s.")
@stop_signals
@reaping
def run(profile: str, controller: str | None, assignments: tuple[str, ...], params_file: str | None,
        rig_assignments: tuple[str, ...], duration: float | None,
        config_path, backend, ema_transport, load_transport, realtime, output_dir, operator, unit_fields,
        force_envelope: bool, rerun_spec: str, as_json: bool, inject_path: str | None, scope_spec: str | None,
        signals: StopSignals, reap: contextlib.ExitStack) -> None:
    """Run PROFILE (a built-in name or a TOML file): connect, configure with readback, arm, start,
    monitor, stop safe; record everything to one MCAP file and judge the metrics.

    Exit codes: 0 passed, 1 a limit failed, 2 bad input (nothing moved), 3 aborted (a monitor, a device
    fault, Ctrl-C, SIGTERM or SIGHUP: the devices were stopped and left safe, the log is complete).
    """
    config = resolve_config(config_path, backend, ema_transport, load_transport, **{
        "backend.realtime": realtime, "run.output_dir": output_dir, "run.operator": operator})
    params = run_parameters(overrides(params_file, parse_assignments(assignments)), config.simulation)
    if rig_assignments and not config.simulation:
        raise BenchError("--rig is for the simulation backend only: on the bench the hardware is what it is")
    rig = params.with_overrides(parse_assignments(rig_assignments))
    unit = unit_identity(parse_assignments(unit_fields))
    if force_envelope and not config.simulation:
        raise BenchError("--force-envelope is for the simulation backend only; on the bench the envelope is the law")
    # the simulation's devices start loading now, on the other core, while this process imports and prepares the
    # run (a fault plan may need them on threads here instead: then open_devices decides)
    early = start_devices(config, rig) if inject_path is None else None
    if early is not None:
        reap.callback(early.close)
    commit = git_commit_started()  # after the fork: the devices' process does not inherit the two git commands
    reap.callback(commit)  # collected, whatever ends the command
    try:
        from ..devices import await_process, open_devices
        from ..recorder import Recorder
        from ..runner import LogUnwritable, Runner

        prof = model.load(profile)
        if duration is not None:
            prof = prof.with_duration(duration)
        from .. import scope

        if scope_spec is not None:
            prof = prof.with_scope(scope.parse_option(scope_spec))
        controller = controller or prof.controller
        scope.spec_of(prof, controller)  # a capture the DSP cannot hold is refused before anything moves
        if config.simulation:
            # not bench.simrun's: that module loads the kernels, which the devices' process loads meanwhile
            from sim_backend.load_step import check_load_step

            check_load_step(prof, rig)
        plan = _fault_plan(inject_path, config)

        from ..rerun_sink import parse_mode

        rerun_mode, rerun_target = parse_mode(rerun_spec)
        path = run_path(config, prof.name, controller)
        # two git commands and a package lookup, while the devices' process is still loading
        software = {"software_version": software_version(), "git_commit": commit()}
        if early is not None:  # the log is begun once the devices answer: a run whose log exists is under way
            await_process(early)
    except BaseException:
        if early is not None:
            early.close()
        raise
    devices = None
    # paced to the wall clock: real-time scheduling for every thread of the run, from the log writer on
    scheduled = contextlib.ExitStack()
    if early is not None:  # until the devices are opened it is told to stop with the run; then they own it (and
        # tell it once their links are closed, so that no reader of a line sees it hang up)
        scheduled.callback(lambda: devices is None and early.stop())
    scheduling = scheduled.enter_context(priority.realtime(config["backend.realtime"] or not config.simulation))
    try:
        with signals.deferred():  # a fork and a handshake: not to be cut in two
            recorder = Recorder(path, library=f"ema-bench {software['software_version']}",
                                full_at_s=plan.disk_full_at_s if plan is not None else None)
    except BaseException:
        scheduled.close()
        raise
    outputs = []  # the run's listeners beside the recorder (bench/listener.py): a new output is one line here
    unwritten = False  # refused because the log could not be written before anything moved
    try:
        _describe_run(recorder, config, prof, controller, software)
        if unit:
            recorder.metadata("unit", unit)
        recorder.metadata("host", {"scheduling": scheduling})
        if plan is not None:  # a rehearsal, and the log says so
            recorder.metadata("fault_plan", {str(i + 1): f.describe() for i, f in enumerate(plan.faults)})
            recorder.attachment(Path(plan.source).name, "application/toml", plan.text.encode())
        if rerun_mode != "off":
            outputs.append(_rerun_sink(rerun_mode, rerun_target, prof, controller, params, config, unit))
        devices = open_devices(config, rig=rig if config.simulation else None, faults=plan, process=early)
        reap.callback(devices.reap)
        recorder.metadata("devices", devices.describe())
        console = _console(as_json)
        if console is not None:
            from ..console import LiveProgress

            outputs.append(LiveProgress(console, f"{prof.name} · {controller}", prof.duration_s))
        result = Runner(devices, config, recorder, force_envelope=force_envelope,
                        listeners=outputs, signals=signals).run(prof, params, controller)
    except Interrupted as err:  # before the runner had the devices: nothing moved
        from ..listener import Event

        recorder.on_event(Event.now(0.0, "host", "end", "operator" if err.by_operator else "terminated", err.describe()))
        raise
    except LogUnwritable:
        unwritten = True
        raise
    finally:
        signals.hold()
        try:
            if devices is not None:  # the links and the devices' process end while the run is logged and indexed
                devices.close(wait=False)
            for output in reversed(outputs):
                output.close()
        finally:
            recorder.close()
            if unwritten:  # nothing moved and the log is not whole: none is left (exit 2)
                recorder.discard()
            scheduled.close()
    if recorder.error is not None and result.end_cause.value != "log_failed":  # it failed as the run ended
        result = dataclasses.replace(result, end_cause=type(result.end_cause)("log_failed"),
                                     detail=f"the run log '{path}' could not be written: {recorder.error}")
    _index(config, result)
    try:
        _report(result, as_json)
    except OSError:  # stdout is a terminal that hung up, or a closed pipe: the log holds the result
        _silence_output()
    if result.end_cause.value != "complete":
        _say_aborted(f"{result.end_cause.value}: {result.detail}; the devices were stopped and left safe;"
                     f" log: {result.mcap}")
        raise SystemExit(EXIT_ABORTED)
    raise SystemExit(EXIT_PASSED if result.passed else EXIT_FAILED)


def run_parameters(values: dict[str, object], simulation: bool) -> DspParams:
    """What the run uploads: the DSP's parameters; in simulation with the simulated hardware's (SimParams).

    On the bench the simulator stays unimported unless a name is none of the DSP's (a fitted friction in a
    parameter file, or a typo): such a name is checked as in simulation, and not uploaded."""
    if simulation or not values.keys() <= set(DspParams.dsp_names()):
        from sim_backend.params import SimParams

        return SimParams().with_overrides(values)
    return DspParams().with_overrides(values)


# set by bench plan for its steps, which it indexes itself (not EMA_BENCH_*: the configuration's prefix)
PLAN_STEP_ENV = "BENCH_PLAN_STEP"
# what --unit may say: the identity fields, and the plan a run belongs to (bench plan passes those)
UNIT_KEYS = ("serial", "part_number", "batch", "plan", "plan_run", "step")


def unit_identity(fields: dict[str, str]) -> dict[str, str]:
    for key, value in fields.items():
        if key not in UNIT_KEYS:
            raise BenchError(f"--unit expects one of {', '.join(UNIT_KEYS)}, but got '{key}'")
        model.check_name(value, f"--unit {key}")
    return fields


def _rerun_sink(mode: str, target: str | None, prof, controller: str, params: DspParams, config: BenchConfig,
                unit: dict[str, str]):
    from ..rerun_sink import RerunSink
    from ..rerun_view import describe_unit, run_info

    info = run_info(prof, controller, params, config.limits, operator=config.operator, backend=config.backend,
                    unit=describe_unit(unit))
    sink = RerunSink(mode, target, info=info, recording_name=f"{prof.name} · {controller}",
                     warn=lambda text: click.echo(f"warning: {text}", err=True))
    if sink.url:
        click.echo(f"Rerun: serving on {sink.url} (rerun --connect {sink.url})", err=True)
    return sink


def _fault_plan(path: str | None, config: BenchConfig):
    """The plan of ``--inject``, checked against the bench it will run on (simulation, the right media)."""
    if path is None:
        return None
    if not config.simulation:
        raise BenchError("--inject is for the simulation backend only: faults are not injected into real devices")
    from sim_backend import faults
    from sim_backend.errors import SimError

    try:
        plan = faults.load(path)
    except SimError as err:  # bench.errors does not know sim_backend's errors: a bench run never imports it
        raise BenchError(str(err)) from err
    if plan.needs_serial and config.transport("ema").kind != "serial":
        raise BenchError(f"fault plan '{path}' corrupts or removes the EMA's serial port, but the EMA is on"
                         f" {config.transport('ema').kind}; set ema.transport = \"serial\"")
    if plan.needs_can and config.transport("load_sim").kind != "can":
        raise BenchError(f"fault plan '{path}' disturbs the load simulator's CAN bus, but it is on"
                         f" {config.transport('load_sim').kind}; set load_sim.transport = \"can\"")
    return plan


def _console(as_json: bool):
    """The live progress line, on stderr when it is a terminal: with --json too, whose object goes to stdout
    (bench plan reads it there and shows each step's progress through a pseudo-terminal)."""
    if not sys.stderr.isatty() and "FORCE_COLOR" not in os.environ and os.environ.get("TTY_COMPATIBLE") != "1":
        return None  # what rich's is_terminal would say, without importing rich (30 ms of the run's start)
    from rich.console import Console

    console = Console(stderr=True)
    return console if console.is_terminal else None


def _describe_run(recorder, config: BenchConfig, prof, controller: str, software: dict[str, str]) -> None:
    """The run's identity, configuration, profile and DBC in the log; ``software``: the version and git commit."""
    recorder.metadata("run", {
        **software, "host": platform.node(),
        "operator": config.operator, "profile": prof.name, "controller": controller,
        "duration_s": prof.duration_s, "backend": config.backend,
        "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="milliseconds"),
        "command": " ".join(sys.argv), "python": platform.python_version(),
    })
    recorder.metadata("config", {k: f"{v} ({config.sources[k]})" for k, v in config.values.items()})
    recorder.attachment("bench.toml", "application/toml", config.as_toml().encode())
    if prof.source and Path(prof.source).is_file():
        recorder.attachment(Path(prof.source).name, "application/toml", Path(prof.source).read_bytes())
    from drivers import catalogue

    recorder.attachment(catalogue.DBC_PATH.name, "text/x-dbc", catalogue.DBC_PATH.read_bytes())


def _index(config: BenchConfig, result) -> None:
    """Every run goes into the output folder's results store (bench history); a plan's steps are indexed by the
    plan (which knows more of them). A store that cannot be written is a warning: the log is the record."""
    from ..history import Store, record_of, store_path

    if not Path(result.mcap).is_file() or os.environ.get(PLAN_STEP_ENV) or result.end_cause.value == "log_failed":
        return  # a log that could not be written is not a record to index (and its disk may be full)
    try:
        with Store(store_path(config["run.output_dir"])) as store:
            measured = (result.metrics.as_dict() if result.metrics is not None else {}, result.passed)
            store.add(record_of(result.mcap, measured))
    except Exception as err:  # the run is over and its log complete: indexing must not change its verdict
        click.echo(f"warning: the run was not indexed in the results store: {str(err).splitlines()[0] if str(err) else err}",
                   err=True)


def _report(result, as_json: bool) -> None:
    if as_json:
        click.echo(json.dumps(result.as_json()))
        return
    from rich.console import Console

    from ..console import metrics_table

    console = Console()
    title = f"{result.profile.name} · {result.controller} · {result.samples}/{result.expected_samples} samples"
    if result.metrics is not None:
        console.print(metrics_table(title, result.metrics, result.verdicts))
    ended = "[green]complete[/]" if result.end_cause.value == "complete" else f"[red]{result.end_cause.value}[/]"
    console.print(f"run ended: {ended} ({result.detail}); dropped samples: {result.dropped_samples}")
    if result.scope:
        s = result.scope
        console.print(f"scope: [red]{s['error']}[/]" if s.get("error") else
                      f"scope: {s['samples']} samples of {'+'.join(s['channels'])} at {s['sample_rate_hz']:g} Hz,"
                      f" trigger {s['trigger']} at t = {s['trigger_t_s']:.4f} s")
    if result.end_cause.value == "complete":
        console.print("[green]PASSED[/]" if result.passed else "[red]FAILED[/]")
    else:
        console.print("[red]ABORTED[/]: the devices were stopped and left safe")
    console.print(f"log: {result.mcap}  (wall time {result.wall_time_s:.2f} s)")
