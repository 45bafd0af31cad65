"""The signals that stop a run (SIGINT, SIGTERM, SIGHUP) turned into one exception in the main thread.

Ctrl-C in a terminal reaches the whole process group, SIGTERM comes from a supervisor, SIGHUP from a
closed terminal: each ends the run as a monitor abort does (bench/runner.py). The first signal
raises :class:`Interrupted` in the main thread; once the run is being finished (:meth:`StopSignals.hold`)
signals are only remembered, so the abort, the wait for safe and the closing of the log are never
cut short by a second Ctrl-C. Inside :meth:`StopSignals.deferred` a signal is raised at the block's end.
"""

from __future__ import annotations

import contextlib
import signal

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Interrupted(BaseException):
    """A stop signal. A BaseException, as KeyboardInterrupt is: no ``except Exception`` may swallow it."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(self.describe())

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def by_operator(self) -> bool:
        return self.signum == signal.SIGINT

    def describe(self) -> str:
        return "interrupted (Ctrl-C, SIGINT)" if self.by_operator else f"terminated ({self.name})"


class StopSignals:
    """Installs the handlers for the ``with`` block, restores the previous ones after it."""

    def __init__(self):
        self.received: list[int] = []
        self._held = False
        self._deferring = 0
        self._raised = False
        self._previous: dict[int, object] = {}

    def __enter__(self) -> "StopSignals":
        for signum in STOP_SIGNALS:
            self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)

    @property
    def first(self) -> Interrupted | None:
        return Interrupted(self.received[0]) if self.received else None

    def hold(self) -> None:
        """From now on only remember signals: the run is being finished."""
        self._held = True

    @contextlib.contextmanager
    def deferred(self):
        """A block that must not be cut in two (a fork, a handshake): a signal is raised at its end."""
        self._deferring += 1
        try:
            yield
        finally:
            self._deferring -= 1
        self._raise_pending()

    def _raise_pending(self) -> None:
        if self.received and not (self._held or self._raised or self._deferring):
            self._raised = True
            raise Interrupted(self.received[0])

    def _handle(self, signum, frame) -> None:
        self.received.append(signum)
        self._raise_pending()
