"""Telemetry messages gathered into compact column arrays as they are read: 8 bytes a field a sample.

A decoded protobuf message, kept with its log time, costs over 1 KB in memory; a 600 s run holds
1.2 million of them. Streamed through :class:`TelemetryColumns` (a ``mcaplog.read`` handler), the
rows are packed into one float64 and one int64 array every few thousand messages and the messages
dropped, so reading a run costs its columns and a few thousand messages, whatever its length.
"""

from __future__ import annotations

import operator

import numpy as np

INT_FIELDS = ("sample_counter", "host_time_ns")  # kept exact: host ns exceed 2**53


class TelemetryColumns:
    """``handler(log_time, message)`` for one telemetry topic; :meth:`columns` gives the arrays."""

    BLOCK = 4096  # rows packed at a time: small against the columns, large against numpy's per-call cost

    def __init__(self):
        self.names: list[str] | None = None  # every field, in the message's order
        self._floats: list[str] = []
        self._ints: list[str] = []
        self._rows_f: list[tuple] = []
        self._rows_i: list[tuple] = []
        self._f = np.empty((0, 0))  # rows x float fields, grown in place
        self._i = np.empty((0, 0), dtype=np.int64)
        self.rows = 0

    def __call__(self, log_time: int, message) -> None:
        if self.names is None:
            self._start(message)
        self._rows_f.append(self._get_f(message))
        self._rows_i.append(self._get_i(message))
        if len(self._rows_f) >= self.BLOCK:
            self._pack()

    def _start(self, message) -> None:
        self.names = [f.name for f in message.DESCRIPTOR.fields]
        self._ints = [n for n in self.names if n in INT_FIELDS]
        self._floats = [n for n in self.names if n not in INT_FIELDS]
        # one C call per message for all the fields; a tuple even for a single field
        self._get_f = _getter(self._floats)
        self._get_i = _getter(self._ints)
        self._f = np.empty((0, len(self._floats)))
        self._i = np.empty((0, len(self._ints)), dtype=np.int64)

    def _pack(self) -> None:
        n = len(self._rows_f)
        if not n:
            return
        end = self.rows + n
        if end > self._f.shape[0]:
            # grown in place: numpy's resize is a realloc, which for a large array moves its pages
            # (mremap) rather than copying them, so the columns never exist twice in memory; it
            # zero-fills what it adds, so a growth of a quarter touches at most a quarter more
            capacity = max(end, self._f.shape[0] * 5 // 4)
            self._f.resize((capacity, self._f.shape[1]), refcheck=False)
            self._i.resize((capacity, self._i.shape[1]), refcheck=False)
        self._f[self.rows:end] = self._rows_f
        self._i[self.rows:end] = self._rows_i
        self.rows = end
        self._rows_f, self._rows_i = [], []

    def columns(self) -> dict[str, np.ndarray]:
        """Field -> array in sample-counter order (a stable sort: duplicates keep their logged order);
        {} if no message came. The arrays are columns of one rows x fields array per type (strided
        views), as the messages were laid out."""
        self._pack()
        if self.names is None:
            return {}
        self._f.resize((self.rows, self._f.shape[1]), refcheck=False)
        self._i.resize((self.rows, self._i.shape[1]), refcheck=False)
        floats, ints = self._f, self._i
        if "sample_counter" in self._ints:
            order = np.argsort(ints[:, self._ints.index("sample_counter")], kind="stable")
            if np.any(order != np.arange(order.size)):
                floats, ints = floats[order], ints[order]
        self._f, self._i = np.empty((0, 0)), np.empty((0, 0), dtype=np.int64)  # the caller has them now
        data = {n: floats[:, k] for k, n in enumerate(self._floats)}
        data.update({n: ints[:, k] for k, n in enumerate(self._ints)})
        return {n: data[n] for n in self.names}


def _getter(names: list[str]):
    if not names:
        return lambda message: ()
    get = operator.attrgetter(*names)
    return get if len(names) > 1 else (lambda message: (get(message),))
