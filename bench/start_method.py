"""How the bench starts its log writer's process: ``fork`` while the process runs one thread, else
``spawn``.

``fork`` copies the process in an instant with everything imported, so the log writer is ready
before anything moves. It is unsafe when another thread may hold a lock at the moment of the fork
(a buffered stream's, a logging handler's, one inside a C library): the child inherits the lock
held and waits on it forever. With one thread nothing is held mid-operation: CPython re-creates
its own locks (the GIL, the import lock, threading's) in the child, and the only other threads
here are native pools built to survive a fork (OpenBLAS, under numpy, shuts its idle pool down
across it). ``bench run`` starts its recorder before any device, Rerun or console thread, so it
forks (tests/test_start_method.py). A caller with threads running (a library user, a second run in one
process) gets ``spawn``: a fresh interpreter that imports what it needs, slower to start
(benchmarks/run_speed.py measures both).
"""

from __future__ import annotations

import multiprocessing
import threading


def context() -> multiprocessing.context.BaseContext:
    return multiprocessing.get_context("fork" if threading.active_count() == 1 else "spawn")
