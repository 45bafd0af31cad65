"""The one protocol every output of a run implements: the recorder, the metrics spool, the Rerun
stream, the console, and any new one (a CSV stream, Foxglove, a test's probe).

After python-can's ``Listener``: a listener is told of the run's start, each sample of each device,
each event and the end, in that order, and is closed by whoever chose it. The runner feeds it live
(bench/runner.py), ``bench replay`` from a log (bench/replay.py). A listener may take a block of
samples at once (``on_ema_columns``, ``on_load_columns``, channel-major arrays) for speed; by default
a block is handed on sample by sample, so a listener that only writes ``on_ema`` sees a replay too.
Live, where a link reads blocks (a serial line as fast as possible), the samples of one read come as one
block and the rest one by one, in order; integer fields (counters, flags, host ns) are int64 arrays.

Live, the sample and event calls come from the links' reader threads, one per device: a listener
must not block in them (append to a queue and do the work elsewhere, as the recorder and the Rerun
stream do). Every method has a default that does nothing.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

from drivers.telemetry import EmaSample, LoadSample


class Event(NamedTuple):
    """A state transition, fault, transport event or the run's end, as the recorder logs it."""

    t_s: float  # device time it belongs to: its device's latest sample (the host's: the EMA's)
    source: str  # "host", "ema", "load_sim"
    kind: str  # "state", "fault", "transport", "end", ...
    detail: str = ""
    state: str = ""
    host_time_ns: int = 0  # host clock when it happened

    @classmethod
    def now(cls, t_s: float, source: str, kind: str, detail: str = "", state: str = "") -> "Event":
        return cls(t_s, source, kind, detail, state, time.time_ns())


@dataclass(frozen=True)
class RunStart:
    """The devices are connected: each as it identified itself (device -> identity fields), and the
    controller the run will run (what its two terms, ctrl_a and ctrl_b, are: drivers.ema.controller_terms)."""

    identities: dict[str, dict] = field(default_factory=dict)
    controller: str = ""  # a Controllers name (cnftsmc, pid, binv); "" if not known


@dataclass(frozen=True)
class RunEnd:
    """How a run ended, as the runner judged it (or as its log says, on replay)."""

    end_cause: str  # EndCause's value: complete, soft_limit, ...
    detail: str
    metrics: dict[str, float | None]  # Metrics.as_dict(); empty when there are none
    verdicts: list  # judge.Verdict
    passed: bool


class Listener:
    """One output of a run; override what it needs."""

    def on_start(self, start: RunStart) -> None:
        pass

    def on_ema(self, sample: EmaSample) -> None:
        pass

    def on_load(self, sample: LoadSample) -> None:
        pass

    def on_ema_columns(self, columns: dict) -> None:
        """A block of EMA samples, channel-major (EmaSample's fields -> arrays), in sample order."""
        if self._takes("on_ema"):
            for row in _rows(columns, EmaSample._fields):
                self.on_ema(EmaSample(*row))

    def on_load_columns(self, columns: dict) -> None:
        if self._takes("on_load"):
            for row in _rows(columns, LoadSample._fields):
                self.on_load(LoadSample(*row))

    def _takes(self, method: str) -> bool:
        """Whether this listener does anything with ``method`` (no rows made for one that does not)."""
        return method in self.__dict__ or getattr(type(self), method) is not getattr(Listener, method)

    def on_event(self, event: Event) -> None:
        pass

    def on_end(self, end: RunEnd) -> None:
        """After the run's last event (the host's ``end``): the metrics against the limits."""

    def close(self) -> None:
        """Let go of what it holds; twice is harmless."""


def _rows(columns: dict, fields: tuple):
    # tolist: Python ints and floats, as a live sample holds them (host ns exceed a float's 2**53)
    return zip(*(columns[name].tolist() for name in fields))


class Broadcast(Listener):
    """Several listeners as one, called in the order given (the recorder first: what is logged is
    queued before anything else sees it)."""

    def __init__(self, listeners):
        self.listeners = list(listeners)
        # bound methods once: the sample path is the hot one (a thousand samples a second per device)
        self._ema = [listener.on_ema for listener in self.listeners]
        self._load = [listener.on_load for listener in self.listeners]

    def on_start(self, start: RunStart) -> None:
        for listener in self.listeners:
            listener.on_start(start)

    def on_ema(self, sample: EmaSample) -> None:
        for on_ema in self._ema:
            on_ema(sample)

    def on_load(self, sample: LoadSample) -> None:
        for on_load in self._load:
            on_load(sample)

    def on_ema_columns(self, columns: dict) -> None:
        for listener in self.listeners:
            listener.on_ema_columns(columns)

    def on_load_columns(self, columns: dict) -> None:
        for listener in self.listeners:
            listener.on_load_columns(columns)

    def on_event(self, event: Event) -> None:
        for listener in self.listeners:
            listener.on_event(event)

    def on_end(self, end: RunEnd) -> None:
        for listener in self.listeners:
            listener.on_end(end)

    def close(self) -> None:
        for listener in reversed(self.listeners):
            listener.close()


class SampleWatcher(Listener):
    """Calls ``fn(sample)`` for each EMA sample: a script's or a test's hook into a run (never blocking)."""

    def __init__(self, fn: Callable[[EmaSample], None]):
        self.on_ema = fn
