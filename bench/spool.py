"""The metrics spool: a run's EMA samples as raw float64 rows in a temporary file, a listener.

The runner computes the run's metrics from the samples as they arrived (bench/runner.py): the
metrics of bench/metrics.py, streamed over the file a block at a time (bench/metrics_stream.py), as
``bench report`` computes them from a log. Holding the samples in a file rather than in memory, and
reading them back in blocks, keeps the bench's memory flat however long the run, at its end too.
"""

from __future__ import annotations

import collections
import os
import tempfile
import threading
from collections.abc import Iterator

import numpy as np

from drivers.telemetry import EmaSample

from .errors import BenchError
from .listener import Listener

FIELDS = EmaSample._fields
ROWS_PER_WRITE = 1000  # a second of samples at 1 kHz: one array conversion and one write each
ROWS_PER_READ = 16384  # 2.6 MB of rows read back at a time: numpy's per-call cost is nothing against them
ROW_BYTES = 8 * len(FIELDS)


class SampleSpool(Listener):
    def __init__(self):
        self._file = tempfile.TemporaryFile()
        self._pending: collections.deque = collections.deque()
        self._lock = threading.Lock()  # the EMA's reader writes, the runner reads at the end
        self._blocked = 0  # samples pending in blocks
        self.error: str | None = None  # why the spool could not be written, once it could not
        self.on_failure = None  # called once with the reason (the runner stops the run: log_failed)

    def on_ema(self, sample: EmaSample) -> None:
        self._pending.append(sample)
        if len(self._pending) >= ROWS_PER_WRITE:
            self._write()

    def on_ema_columns(self, columns: dict) -> None:
        """A block of samples: packed at once, after the rows before it (added for the block path, bench/listener.py)."""
        self._pending.append(np.column_stack([columns[f] for f in FIELDS]).astype("<f8"))
        self._blocked += len(columns["t_s"])
        if len(self._pending) + self._blocked >= ROWS_PER_WRITE:
            self._write()

    def _write(self) -> None:
        with self._lock:
            items = [self._pending.popleft() for _ in range(len(self._pending))]
            self._blocked = 0
            if not items or self.error is not None:
                return
            try:
                self._file.write(_packed(items))
            except OSError as err:
                from .mcapwriter import write_error

                self.error = f"the sample spool (for the metrics): {write_error(err)}"
                if self.on_failure is not None:
                    self.on_failure(self.error)

    def rows(self) -> int:
        """The samples so far, all on file: what :meth:`blocks` and :meth:`columns` read up to."""
        self._write()
        if self.error is not None:
            raise BenchError(self.error)
        with self._lock:
            self._file.flush()
            return os.fstat(self._file.fileno()).st_size // ROW_BYTES

    def blocks(self, rows: int, per_block: int | None = None) -> Iterator[dict[str, np.ndarray]]:
        """The first ``rows`` samples (:meth:`rows`), channel-major, ``per_block`` at a time, in arrival
        order (bench/ordered.py puts them in sample order, as :meth:`columns` does)."""
        step = (per_block or ROWS_PER_READ) * ROW_BYTES
        end = rows * ROW_BYTES
        for offset in range(0, end, step):
            data = os.pread(self._file.fileno(), min(step, end - offset), offset)
            block = np.frombuffer(data, dtype="<f8").reshape(-1, len(FIELDS))
            yield {name: block[:, i] for i, name in enumerate(FIELDS)}

    def columns(self, rows: int | None = None) -> dict[str, np.ndarray]:
        """Every EMA sample so far (or the first ``rows``), channel-major, in sample order: the whole run in
        memory, 136 bytes a sample (the runner streams instead; this is for a sample that came too late
        for the stream to put in place)."""
        count = self.rows() if rows is None else rows
        data = os.pread(self._file.fileno(), count * ROW_BYTES, 0)
        table = np.frombuffer(data, dtype="<f8").reshape(-1, len(FIELDS))
        if table.shape[0] > 1 and not np.all(np.diff(table[:, 0]) > 0):  # arrival order is sample order, as a rule
            table = table[np.argsort(table[:, 0], kind="stable")]
        return {name: table[:, i] for i, name in enumerate(FIELDS)}

    def close(self) -> None:
        self._file.close()


def _packed(items: list) -> bytes:
    """Rows (samples) and blocks (float64 arrays, a row a sample), in order, as the file's float64 rows."""
    parts, rows = [], []
    for item in items:
        if isinstance(item, np.ndarray):
            if rows:
                parts.append(np.array(rows, dtype="<f8"))
                rows = []
            parts.append(item)
        else:
            rows.append(item)
    if rows:
        parts.append(np.array(rows, dtype="<f8"))
    return b"".join(p.tobytes() for p in parts)
