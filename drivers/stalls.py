"""A clock that stops while this process was not running, so that a timeout judges the peer, not its own absence.

A watchdog measures how long the other side has been quiet. When the watchdog's own process was not running,
the silence it finds on waking is its own: this machine (a virtual machine) freezes both of its processors
at once for up to 200 ms about once a minute, idle or not (docs/RELIABILITY.md, "The machine freezes";
``benchmarks/machine_stalls.py`` measures it with nothing of ours running), and a loaded machine keeps a
process off the processor for as long. Host and virtual devices freeze together then: no heartbeat was sent,
no telemetry was made, and a 0.1 s telemetry timeout or a 0.25 s heartbeat watchdog that counts wall time
trips on the first sample after it, ending a run nothing was wrong with.

:class:`RunningClock` is monotonic time minus the spans in which the process's periodic threads woke later
than they asked by more than a tolerance. Every thread that sleeps until a deadline reports that deadline
when it wakes (:meth:`RunningClock.woke`); spans reported by several threads for the same freeze are merged,
so a freeze counts once. A timeout compares two readings of :meth:`RunningClock.now`. One processor can stop
alone too, with the threads whose wake-ups it holds, while the process's other threads run: a timeout about to
trip first waits (:meth:`RunningClock.wait_until_running`, bounded) until no sleeping thread is overdue, so that
the late ones have reported their stall.

What this does not excuse: a peer that is quiet while this process runs on time is timed exactly as before,
and on a real bench the devices' watchdogs run on the DSPs' own clocks, which a host's freeze does not stop
(a host that freezes for longer than their timeout ends the run there; docs/protocol.md, "Watchdog").
The virtual devices use it because they are simulations: their device time is the time they ran.
"""

from __future__ import annotations

import threading
import time
from collections import deque

TOLERANCE_S = 0.02  # later than this past its deadline, a thread was not running (the run loops' periods are 1-10 ms)
SPANS_KEPT = 64  # recent spans kept for merging; a freeze's reports arrive within milliseconds of each other
WAIT_RUNNING_MAX_S = 0.5  # a timeout about to trip waits at most this for the process's overdue threads
STALE_S = 5.0  # a thread this far past its deadline is not in a freeze (it ended, or is blocked elsewhere): ignored


class RunningClock:
    """Monotonic seconds that do not advance across the process's own stalls."""

    def __init__(self, tolerance_s: float = TOLERANCE_S, monotonic=time.monotonic):
        self.tolerance_s = tolerance_s
        self._monotonic = monotonic
        self._lock = threading.Lock()
        self._spans: deque[list[float]] = deque(maxlen=SPANS_KEPT)  # merged [start, end], monotonic, in order
        self._lost_s = 0.0
        self._asleep: dict[int, float] = {}  # thread -> the monotonic deadline it sleeps until
        self.count = 0  # stalls seen (merged)
        self.longest_s = 0.0

    def now(self) -> float:
        """Monotonic time less every stall seen so far."""
        return self._monotonic() - self._lost_s

    @property
    def lost_s(self) -> float:
        return self._lost_s

    def deadline(self, delay_s: float) -> float:
        """The calling thread is about to sleep ``delay_s``: its monotonic deadline, to give :meth:`woke` when it
        wakes (however it wakes). Until then the thread counts as asleep, and past its deadline as overdue."""
        deadline = self._monotonic() + delay_s
        self._asleep[threading.get_ident()] = deadline
        return deadline

    def woke(self, deadline: float) -> float:
        """A thread that slept until the monotonic ``deadline`` runs again; returns the stall it saw (0.0 if it
        was on time). Lateness beyond the tolerance is a span the process did not run: from the deadline to now."""
        self._asleep.pop(threading.get_ident(), None)
        now = self._monotonic()
        if now - deadline <= self.tolerance_s:
            return 0.0
        with self._lock:
            return self._add(deadline, now)

    def overdue_s(self) -> float:
        """How far past its deadline the latest of the process's sleeping threads is (0.0: all on time). A
        processor of this virtual machine can stop on its own, with the threads whose wake-ups it holds (a
        timer, a pseudo-terminal's delivery), while the others run: then some threads are overdue, and what the
        running ones see (a quiet line) is not yet to be believed."""
        now = self._monotonic()
        late = max((now - d for d in list(self._asleep.values()) if now - d < STALE_S), default=0.0)
        return late if late > self.tolerance_s else 0.0

    def wait_until_running(self, max_s: float, poll_s: float = 0.001) -> float:
        """Wait, at most ``max_s``, while a thread of this process is overdue (:meth:`overdue_s`); when it wakes
        it reports its stall, so a timeout read after this discounts it. Returns the seconds waited."""
        start = self._monotonic()
        while self.overdue_s() and self._monotonic() - start < max_s:
            time.sleep(poll_s)
        return self._monotonic() - start

    def _add(self, start: float, end: float) -> float:
        before = self._lost_s
        spans = self._spans
        merged = [start, end]
        while spans and spans[-1][1] >= start:  # overlaps the newest spans: the same freeze, seen by another thread
            last = spans.pop()
            self._lost_s -= last[1] - last[0]
            self.count -= 1
            merged = [min(merged[0], last[0]), max(merged[1], last[1])]
        spans.append(merged)
        self._lost_s += merged[1] - merged[0]
        self.count += 1
        self.longest_s = max(self.longest_s, merged[1] - merged[0])
        return self._lost_s - before

    def summary(self) -> dict:
        """For a run's metadata: how often and how long this process was not running."""
        return {"stalls": self.count, "lost_s": round(self._lost_s, 6), "longest_s": round(self.longest_s, 6),
                "tolerance_s": self.tolerance_s}


CLOCK = RunningClock()  # one per process: every thread of it freezes together
