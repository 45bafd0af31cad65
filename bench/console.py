"""What the console shows: the metrics table with PASS/FAIL per limit, and a run's live progress line."""

from __future__ import annotations

import threading

from rich.console import Console
from rich.table import Table

from drivers.telemetry import EmaSample

from .judge import Verdict
from .listener import Listener
from .metrics import Metrics


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.4g}"


def metrics_table(title: str, metrics: Metrics, verdicts: list[Verdict]) -> Table:
    table = Table(title=title)
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_column("limit")
    table.add_column("result")
    by_name = {v.metric: v for v in verdicts}
    for name, value in metrics.as_dict().items():
        v = by_name.get(name)
        if value is None and v is None:
            continue
        result = "" if v is None else {True: "[green]PASS[/]", False: "[red]FAIL[/]", None: "n/a"}[v.passed]
        table.add_row(name, _fmt(value), "" if v is None else v.limit.describe(), result)
    return table


class LiveProgress(Listener):
    """A progress bar with elapsed and remaining time and the latest key values, refreshed 5 times a second,
    from its construction until :meth:`close`.

    ``on_ema`` only stores the sample; a thread of its own renders it, so acquisition never waits.
    """

    def __init__(self, console: Console, label: str, duration_s: float):
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self._progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(bar_width=16), TextColumn("{task.fields[device_time]}"),
            TimeElapsedColumn(), TimeRemainingColumn(compact=True), TextColumn("{task.fields[values]}"),
            console=console, refresh_per_second=5, transient=False,
        )
        self._duration_s = duration_s
        self._task = self._progress.add_task(label, total=duration_s, device_time="", values="")
        self._latest = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._refresh, name="progress", daemon=True)
        self._progress.start()
        self._thread.start()

    def on_ema(self, sample) -> None:
        self._latest = sample

    def on_ema_columns(self, columns: dict) -> None:
        """A block: only its last sample is shown."""
        self._latest = EmaSample(*(columns[f][-1].item() for f in EmaSample._fields))

    def _refresh(self) -> None:
        while not self._stop.wait(0.2):
            s = self._latest
            if s is not None:
                self._show(s)

    def _show(self, s) -> None:
        self._progress.update(
            self._task, completed=s.t_s + 1e-3, device_time=f"{s.t_s + 1e-3:.2f}/{self._duration_s:g} s",
            values=f"θs {s.theta_s_rad:+.4f}/{s.theta_s_ref_rad:+.4f} rad i_q {s.i_q_a:+5.2f} A",
        )

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join()
        if self._latest is not None:
            self._show(self._latest)  # the line ends where the run ended
        self._progress.stop()
