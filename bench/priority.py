"""Real-time scheduling for a run paced to the wall clock, where the machine allows it.

A run in real time must not be starved by other work on the host: a late heartbeat trips the
devices' watchdog, late telemetry the host's own monitor. Raised here (SCHED_RR) in the main
thread before the run's threads start, every thread of the run inherits it, the log writer too;
it is put back when the run ends. Without the privilege (CAP_SYS_NICE) the run goes on at normal
priority and the log's metadata says so.
"""

from __future__ import annotations

import contextlib
import os

RT_PRIORITY = 10  # SCHED_RR 1..99: above every normal process, below the kernel's own threads (50)


@contextlib.contextmanager
def realtime(enabled: bool = True):
    """Yields what the run got, in words ("SCHED_RR 10", "normal (Operation not permitted)")."""
    if not enabled or not hasattr(os, "sched_setscheduler"):
        yield "normal (not requested)" if enabled is False else "normal (no sched_setscheduler here)"
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(RT_PRIORITY))
    except OSError as err:
        yield f"normal ({err.strerror})"
        return
    try:
        yield f"SCHED_RR {RT_PRIORITY}"
    finally:
        os.sched_setscheduler(0, policy, param)


@contextlib.contextmanager
def normal():
    """Normal scheduling for what runs as fast as it can (a simulation not paced to the clock): inherited from
    a real-time parent, a busy process at SCHED_RR would hold a processor from everything below it for a
    whole time slice (100 ms) at a time. Yields what it got, in words; puts back what was there."""
    if not hasattr(os, "sched_setscheduler") or os.sched_getscheduler(0) not in (os.SCHED_RR, os.SCHED_FIFO):
        yield "normal"
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError as err:
        yield f"unchanged ({err.strerror})"
        return
    try:
        yield "normal (was real-time)"
    finally:
        os.sched_setscheduler(0, policy, param)
