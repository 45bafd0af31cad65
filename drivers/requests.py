"""Request and reply on a link: a mailbox per reply message, a deadline per request, a window in flight.

The mechanics only: which messages a device answers with, and how long the host waits. What a reply
means (a refusal, a wrong readback) is the device client's business (drivers/device.py).
"""

from __future__ import annotations

import collections
import queue
import threading
import time
from collections.abc import Callable, Hashable, Sequence

from . import catalogue
from .errors import DeviceTimeoutError
from .link import Link
from .transport import Frame

PIPELINE_WINDOW = 8  # requests in flight at once: well inside a DSP's receive mailboxes
REPLIES = ("IDENTITY", "PARAM_VALUE", "PROFILE_ACK", "CMD_ACK")  # what a device sends only when asked


class Requests:
    """One device's requests on ``link``: sent under one lock, each reply awaited for ``timeout_s``."""

    def __init__(self, link: Link, node: int, label: str, timeout_s: float):
        self.link = link
        self.node = node
        self.label = label
        self.timeout_s = timeout_s
        self._boxes = {suffix: queue.SimpleQueue() for suffix in REPLIES}
        self._lock = threading.Lock()
        self._handlers = [(self.message(suffix), self._mailbox(suffix)) for suffix in REPLIES]
        for message, handler in self._handlers:
            link.subscribe(message, handler)

    def message(self, suffix: str) -> str:
        """This device's message of that suffix: ``message("STATUS")`` -> ``"EMA_STATUS"``."""
        return catalogue.message_name(self.node, suffix)

    def await_reply(self, reply: str, match: Callable[[tuple], bool], what: str) -> tuple:
        """The first ``reply`` that ``match`` accepts (one that came before the call counts)."""
        return self._await(reply, match, what)

    def ask(self, request: str, values: tuple, reply: str, match: Callable[[tuple], bool], what: str) -> tuple:
        """Send ``request`` and return the first ``reply`` that ``match`` accepts."""
        with self._lock:
            self.link.send(self.message(request), values)
            return self._await(reply, match, what)

    def pipeline(self, request: str, requests: Sequence[tuple[Hashable, tuple]], reply: str,
                 key_of: Callable[[tuple], Hashable], match: Callable[[tuple], bool], what: str,
                 check: Callable[[tuple], None]) -> dict[Hashable, tuple]:
        """Send ``requests`` (key, values) with a window in flight; returns key -> reply.

        ``match`` picks this exchange's replies (``key_of`` names the request each answers); ``check``
        sees each as it arrives and may raise, which ends the exchange there."""
        message = self.message(request)
        results: dict[Hashable, tuple] = {}
        pending = collections.deque(requests)
        in_flight: set[Hashable] = set()
        with self._lock:
            while pending or in_flight:
                while pending and len(in_flight) < PIPELINE_WINDOW:
                    key, values = pending.popleft()
                    self.link.send(message, values)
                    in_flight.add(key)
                answer = self._await(reply, lambda v: key_of(v) in in_flight and match(v), what)
                in_flight.discard(key_of(answer))
                check(answer)
                results[key_of(answer)] = answer
        return results

    def close(self) -> None:
        for message, handler in self._handlers:
            self.link.unsubscribe(message, handler)
        self._handlers = []

    def _mailbox(self, suffix: str) -> Callable[[tuple, Frame], None]:
        box = self._boxes[suffix]
        return lambda values, frame: box.put(values)

    def _await(self, suffix: str, match: Callable[[tuple], bool], what: str) -> tuple:
        box = self._boxes[suffix]
        deadline = time.monotonic() + self.timeout_s
        while True:
            remaining = deadline - time.monotonic()
            try:
                values = box.get(timeout=max(remaining, 0.0)) if remaining > 0 else box.get_nowait()
            except queue.Empty:
                raise DeviceTimeoutError(
                    f"{self.label} on {self.link.name} sent no {what} within {self.timeout_s:g} s;"
                    " check that it is powered, connected and configured for this bus"
                ) from None
            if match(values):
                return values
