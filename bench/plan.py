"""``bench plan``'s job: run a plan's steps for one unit, each through ``bench run``, then report and index.

Each step is one ``bench run`` process (the same runner, the same safety on every exit path, one MCAP
each, all in the plan run's folder); the step's profile, with its overrides, is written beside its log
and attached to it. A signal to the plan (Ctrl-C, SIGTERM, SIGHUP) is passed once to the running step,
which aborts safe; the plan then stops where it was and says so. Every finished step is indexed in the
results store as it ends, so an interrupted plan keeps what it did.
"""

from __future__ import annotations

import datetime
import json
import os
import signal
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from profiles import model

from . import history
from .errors import BenchError
from .outfiles import write_text
from .planfile import Plan, Step

EXIT_PASSED, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_ABORTED = 0, 1, 2, 3
STATUS = {EXIT_PASSED: "passed", EXIT_FAILED: "failed", EXIT_BAD_INPUT: "refused", EXIT_ABORTED: "aborted"}


@dataclass
class StepResult:
    index: int
    step: Step
    status: str  # passed, failed, refused, aborted, not run
    mcap: str | None = None
    result: dict | None = None  # bench run's JSON
    message: str = ""  # the step's last line on stderr when it did not pass or fail

    @property
    def metrics(self) -> dict:
        return (self.result or {}).get("metrics", {})


@dataclass
class PlanRun:
    plan: Plan
    id: str
    folder: Path
    unit: dict[str, str]
    operator: str
    started: str
    steps: list[StepResult] = field(default_factory=list)
    finished: str = ""
    stopped_at: str | None = None  # the step where the plan stopped, and why
    signal_name: str | None = None

    @property
    def passed(self) -> bool:
        return self.stopped_at is None and all(s.status == "passed" for s in self.steps)


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="milliseconds")


class _Signals:
    """While a step runs: the plan's signals are caught, passed once to the step, and remembered."""

    NAMES = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM", signal.SIGHUP: "SIGHUP"}

    def __init__(self):
        self.received: int | None = None
        self.child: subprocess.Popen | None = None
        self._previous = {}

    def __enter__(self):
        for sig in self.NAMES:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def _handle(self, signum, frame):
        first = self.received is None
        self.received = signum
        if first and self.child is not None and self.child.poll() is None:
            self.child.send_signal(signum)  # the step aborts safe and closes its log


def step_command(plan_run: PlanRun, step: Step, profile_path: Path, run_args: list[str]) -> list[str]:
    cmd = [sys.executable, "-m", "bench", "run", str(profile_path), "--controller", step.controller,
           "--output-dir", str(plan_run.folder), "--json"]
    for key, value in {**plan_run.unit, "plan": plan_run.plan.name, "plan_run": plan_run.id, "step": step.name}.items():
        cmd += ["--unit", f"{key}={value}"]
    for name, value in step.overrides.items():
        cmd += ["--set", f"{name}={value}"]
    return cmd + list(run_args)


def execute(plan: Plan, output_dir: str | Path, operator: str, run_args: list[str], on_event=None) -> PlanRun:
    """Run every step in order; ``on_event(text)`` hears of each step's start and end."""
    say = on_event or (lambda text: None)
    if not plan.unit.get("serial"):
        raise BenchError("the plan needs the unit's serial number: give it with --unit SERIAL")
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    run_id = f"{stamp}_{model.file_stem(plan.name)}_{model.file_stem(plan.unit['serial'])}"
    folder = Path(output_dir) / "plans" / run_id
    try:
        folder.mkdir(parents=True, exist_ok=False)
    except OSError as err:
        raise BenchError(f"cannot make the plan's folder '{folder}': {err.strerror or err}") from err
    pr = PlanRun(plan, run_id, folder, dict(plan.unit), operator, _now())
    store = history.Store(history.store_path(output_dir))
    try:
        with _Signals() as signals:
            for i, step in enumerate(plan.steps, 1):
                if signals.received is not None:
                    break
                say(f"step {i}/{len(plan.steps)}: {step.name} ({step.profile.name}, {step.controller})")
                res = _run_step(pr, i, step, run_args, signals)
                pr.steps.append(res)
                if res.mcap and Path(res.mcap).is_file():
                    try:
                        store.add(history.record_of(res.mcap))
                    except BenchError as err:
                        say(f"  not indexed: {err}")
                say(f"  {res.status}" + (f": {res.message}" if res.message else "") + (f" · {res.mcap}" if res.mcap else ""))
                if signals.received is not None:
                    pr.signal_name = _Signals.NAMES[signals.received]
                    pr.stopped_at = f"{step.name} ({pr.signal_name})"
                    break
                if res.status != "passed" and step.on_fail == "stop":
                    pr.stopped_at = f"{step.name} ({res.status})"
                    break
        for step in plan.steps[len(pr.steps):]:
            pr.steps.append(StepResult(len(pr.steps) + 1, step, "not run"))
        pr.finished = _now()
        store.add_plan_run({"id": pr.id, "plan": plan.name, "unit_serial": pr.unit.get("serial"),
                            "part_number": pr.unit.get("part_number"), "batch": pr.unit.get("batch"),
                            "started": pr.started, "finished": pr.finished, "passed": int(pr.passed),
                            "stopped_at": pr.stopped_at, "folder": str(folder), "operator": operator})
    finally:
        store.close()
    return pr


def _run_step(pr: PlanRun, index: int, step: Step, run_args: list[str], signals: _Signals) -> StepResult:
    profile_path = pr.folder / f"{index:02d}_{model.file_stem(step.name)}.toml"
    write_text(profile_path, model.to_toml(step.profile), "--output-dir")  # whole or absent
    cmd = step_command(pr, step, profile_path, run_args)
    # a session of its own: a terminal's Ctrl-C reaches the plan, which passes it on exactly once
    relay = _StderrRelay(live=sys.stderr.isatty())
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=relay.child_end, text=True, start_new_session=True,
                             env={**os.environ, "PYTHONUNBUFFERED": "1", "BENCH_PLAN_STEP": "1"})
    relay.started()
    signals.child = child
    out, _ = child.communicate()  # a signal meanwhile runs _Signals' handler; the wait resumes (PEP 475)
    signals.child = None
    err = relay.finish()
    result = None
    for line in reversed(out.strip().splitlines()):
        try:
            result = json.loads(line)
            break
        except ValueError:
            continue
    status = STATUS.get(child.returncode, "aborted")
    message = ""
    if result is None and signals.received is not None:
        # the signal came while the step was starting: it stopped before it connected, nothing moved
        return StepResult(index, step, "aborted", None, None, "interrupted before the run started: nothing moved")
    if status in ("refused", "aborted"):
        lines = [ln for ln in err.strip().splitlines() if ln.strip()]
        message = lines[-1] if lines else f"exit {child.returncode}"
        if result and result.get("end_cause") and status == "aborted":
            message = f"{result['end_cause']}: {result.get('detail', '')}".strip(": ")
    return StepResult(index, step, status, (result or {}).get("mcap"), result, message)


class _StderrRelay:
    """The step's stderr: on a terminal, a pseudo-terminal whose output is copied to ours as it comes, so the
    step draws its own live progress line; otherwise a pipe. Either way the text is kept for the report."""

    def __init__(self, live: bool):
        import threading

        self.live = live
        self.chunks: list[bytes] = []
        if live:
            self.master, self.child_end = os.openpty()
        else:
            self.master, self.child_end = os.pipe()
        self.thread = threading.Thread(target=self._copy, name="plan step stderr", daemon=True)

    def started(self) -> None:
        os.close(self.child_end)  # the child holds its own copy; the reader sees EOF when it exits
        self.thread.start()

    def _copy(self) -> None:
        while True:
            try:
                data = os.read(self.master, 4096)
            except OSError:  # a pseudo-terminal's master reads EIO once the child side is closed
                break
            if not data:
                break
            self.chunks.append(data)
            if self.live:
                sys.stderr.buffer.write(data)
                sys.stderr.flush()

    def finish(self) -> str:
        self.thread.join(timeout=5.0)
        os.close(self.master)
        return b"".join(self.chunks).decode("utf-8", "replace").replace("\r\n", "\n")
