"""What a worker process does with a batch of points: each one a ``bench sim`` run, returned as table rows.

Runs in pool workers and on Dask workers alike; the compiled kernel is loaded once per process
(:func:`warm_up`), then every point costs the simulation and its metrics only.
"""

from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass

import numpy as np

from profiles.errors import ProfileError
from profiles.model import Profile
from sim_backend.errors import SimError

from ..simrun import run_profile
from .model import with_fields
from .plan import Point


@dataclass(frozen=True)
class Job:
    """Everything a worker needs besides the points; small, so it travels with every batch."""

    profiles: dict[str, Profile]
    fixed: dict[str, object]
    sample_rate_hz: float
    seed: int


_warm = False
_version: str | None = None


def software_version() -> str:
    """This process's package version and git commit (+dirty), for the rows it computes: on a cluster
    each worker reports its own install."""
    global _version
    if _version is None:
        import subprocess

        from .. import __version__

        here = os.path.dirname(os.path.abspath(__file__))
        try:
            out = subprocess.run(["git", "-C", here, "describe", "--always", "--dirty"], capture_output=True,
                                 text=True, timeout=5)
            commit = out.stdout.strip() if out.returncode == 0 else ""
        except (OSError, subprocess.SubprocessError):
            commit = ""
        _version = f"{__version__}+{commit}" if commit else __version__
    return _version


def warm_up() -> None:
    """Load (or compile) the simulation kernel once in this process; both controllers share it."""
    global _warm
    if _warm:
        return
    from profiles import model
    from sim_backend.engine import Simulation
    from sim_backend.params import SimParams

    from ..simrun import scenario_for

    Simulation(SimParams(), "pid", scenario_for(model.load("step")))
    _warm = True


def pool_worker_start(parent_pid: int) -> None:
    """A pool worker's initializer: die with the parent (a killed ``bench sweep`` leaves no orphans), then warm up."""
    _exit_with_parent(parent_pid)
    warm_up()


def _exit_with_parent(parent_pid: int) -> None:
    import signal
    import sys

    if sys.platform.startswith("linux"):
        import ctypes

        try:  # PR_SET_PDEATHSIG: the kernel sends SIGTERM to this process when its parent exits
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before the line above
        os._exit(1)
    if not sys.platform.startswith("linux"):
        import threading

        def watch():
            while os.getppid() == parent_pid:
                time.sleep(1.0)
            os._exit(1)

        threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def run_batch(job: Job, batch: list[Point]) -> list[dict]:
    warm_up()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    return [run_point(job, point, worker) for point in batch]


def run_point(job: Job, point: Point, worker: str = "") -> dict:
    from sim_backend.params import SimParams

    row = {"point_id": point.point_id, "sample": point.sample, "profile": point.profile,
           "controller": point.controller, "seed": job.seed, "version": software_version(), "worker": worker,
           "error": None, "passed": None, "wall_time_s": None, "sim_time_s": None}
    row.update({f"param.{k}": v for k, v in point.values.items()})
    start = time.perf_counter()
    try:
        params = SimParams().with_overrides({**job.fixed, **point.sim_values})
        profile = with_fields(job.profiles[point.profile], point.field_values)
        outcome = run_profile(profile, params, point.controller, job.sample_rate_hz)
        if not np.isfinite(outcome.result.data["theta_s_true_rad"]).all():
            raise FloatingPointError("the simulation diverged (non-finite flap angle)")
    # A point that cannot be simulated is a result of the study, not the end of it; other exceptions are bugs.
    except (SimError, ProfileError, ArithmeticError, ValueError) as err:
        row["error"] = f"{type(err).__name__}: {err}"
        row["wall_time_s"] = time.perf_counter() - start
        row["finished_ns"] = time.time_ns()
        return row
    row["sim_time_s"] = profile.duration_s
    row["wall_time_s"] = time.perf_counter() - start
    row.update({f"metric.{k}": v for k, v in outcome.metrics.as_dict().items()})
    row.update({f"pass.{v.metric}": v.passed for v in outcome.verdicts})
    row["passed"] = outcome.passed
    row["finished_ns"] = time.time_ns()
    return row
