"""Telemetry topics of a log read in parallel, one process per topic: most of a long run's reading
is protobuf decoding, which one core does at about 4.5 s per topic of a 10-minute run."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .mcaplog import read


def _topic_columns(path: str, topic: str) -> dict[str, np.ndarray]:
    return read(path, topics={topic}).telemetry(topic)


def telemetry_columns(path: str | Path, topics: list[str], while_reading=None) -> dict[str, dict[str, np.ndarray]]:
    """Several telemetry topics as arrays, each read by a process of its own (one core each: a
    10-minute run's two topics take about 4.5 s apiece, most of it protobuf decoding).
    ``while_reading()`` runs in this process meanwhile; its result is returned under ``None``."""
    import concurrent.futures

    from . import start_method

    path = str(path)
    # with fork, the pool forks its workers before it starts its own threads (bench/start_method.py)
    with concurrent.futures.ProcessPoolExecutor(max_workers=len(topics), mp_context=start_method.context()) as pool:
        futures = {t: pool.submit(_topic_columns, path, t) for t in topics}
        extra = while_reading() if while_reading is not None else None
        out = {t: f.result() for t, f in futures.items()}
    out[None] = extra
    return out
