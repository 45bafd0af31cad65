"""``bench sweep``'s job without the CLI: plan the points, skip those the table has, run the rest, tally."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from . import executors, plan, worker
from .model import Study
from .table import TableWriter, schema_for


@dataclass
class Tally:
    """Counts as points finish; ``time_left_s`` from the rate so far."""

    total: int
    skipped: int = 0
    done: int = 0
    failed: int = 0  # ran, and a limit failed
    errors: int = 0  # could not be simulated
    sim_s: float = 0.0
    start: float = field(default_factory=time.perf_counter)

    def add(self, rows: list[dict]) -> None:
        for r in rows:
            self.done += 1
            if r["error"] is not None:
                self.errors += 1
            elif r["passed"] is False:
                self.failed += 1
            self.sim_s += r["sim_time_s"] or 0.0

    @property
    def elapsed_s(self) -> float:
        return time.perf_counter() - self.start

    @property
    def todo(self) -> int:
        return self.total - self.skipped

    @property
    def time_left_s(self) -> float | None:
        return None if self.done == 0 else self.elapsed_s / self.done * (self.todo - self.done)


def job_for(study: Study) -> worker.Job:
    return worker.Job(study.profiles, study.fixed, study.sample_rate_hz, study.seed)


def run_sweep(study: Study, out: Path, executor, resume: bool = False, force: bool = False,
              batch: int | None = None, on_progress: Callable[[Tally], None] = lambda t: None) -> Tally:
    """Run every point of ``study`` that ``out`` does not hold yet; the table is complete when this returns.

    On an interruption (Ctrl-C, a lost pool worker) the finished points are merged into the table first.
    """
    points = plan.points(study)  # every point checked before any runs
    writer = TableWriter(out, schema_for(study, "sweep"), resume, force)
    todo = [p for p in points if p.point_id not in writer.done]
    tally = Tally(len(points), skipped=len(points) - len(todo))
    on_progress(tally)
    try:
        if todo:
            with executor:
                duration = max(p.duration_s for p in study.profiles.values())
                size = batch or executors.batch_size(len(todo), executor.workers, duration)
                for rows in executor.run(job_for(study), executors.batches(todo, size)):
                    tally.add(writer.add(rows))
                    on_progress(tally)
    finally:
        writer.close()
    return tally
