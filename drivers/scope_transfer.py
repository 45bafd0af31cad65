"""Block transfer for the scope's upload: ISO 15765-2 (ISO-TP, the ``can-isotp`` package) over a :class:`Link`.

ISO-TP segments a block into a first frame and numbered consecutive frames, with flow control from
the receiver; it is what CAN tools and DSP drive firmware already speak, so the project writes no
transfer protocol of its own. It runs over the link, not over a python-can bus of its own: the
link's reader thread stays the only reader of the medium (and the recorder's taps see every frame),
and the same two catalogue messages (``EMA_SCOPE_DATA``, ``EMA_SCOPE_FLOW``) carry it on CAN and, as
ordinary envelope frames, on the serial line. Every frame is padded to 8 bytes, the DLC the
catalogue defines for both.

can-isotp's state machine (``TransportLayerLogic``) is driven here by the calling thread, so a
transfer starts no thread of its own and leaves none behind. It is made at the first transfer: can-isotp
imports python-can, which a run on serial lines (and its devices' process) otherwise never needs to start.
"""

from __future__ import annotations

import functools
import queue
import threading
import time
from typing import TYPE_CHECKING

from .errors import DriverError
from .link import Link
from .transport import Frame

PADDING = 0x00
RX_BLOCKSIZE = 16  # consecutive frames between two flow-control frames: the receiver paces the sender
FRAME_TIMEOUT_MS = 1000  # N_Bs / N_Cr: a missing flow-control or consecutive frame (ISO 15765-2: 1 s)
POLL_S = 0.005

if TYPE_CHECKING:
    import isotp


@functools.cache
def _stale() -> tuple[type[Exception], ...]:
    """can-isotp's errors for frames of an older, abandoned transfer arriving late."""
    import isotp

    return isotp.errors.UnexpectedConsecutiveFrameError, isotp.errors.UnexpectedFlowControlError


class BlockTransferError(DriverError):
    """A block did not arrive whole: a frame lost or out of sequence, a timeout, the far end gone."""


class IsoTpEndpoint:
    """One end of the scope's ISO-TP channel on ``link``: frames out as ``tx_message``, in as ``rx_message``."""

    def __init__(self, link: Link, tx_message: str, rx_message: str, *, drop=None):
        """``drop(n)``: leave out the n-th frame this end sends (from 0, counted over its life), for tests
        of a lost frame; None: send every frame."""
        self.link = link
        self._tx_id = link.codec[tx_message].frame_id
        self._rx_message = rx_message
        self._rx: queue.SimpleQueue = queue.SimpleQueue()
        self._errors: list[str] = []
        self.drop = drop
        self.frames_sent = 0
        self.frames_dropped = 0
        self._rx_id = link.codec[rx_message].frame_id
        self._logic: isotp.TransportLayerLogic | None = None
        link.subscribe(rx_message, self._on_frame)

    @property
    def _stack(self) -> isotp.TransportLayerLogic:
        if self._logic is None:
            import isotp

            address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=self._tx_id, rxid=self._rx_id)
            params = {"tx_padding": PADDING, "tx_data_length": 8, "tx_data_min_length": 8, "blocksize": RX_BLOCKSIZE,
                      "stmin": 0, "rx_flowcontrol_timeout": FRAME_TIMEOUT_MS,
                      "rx_consecutive_frame_timeout": FRAME_TIMEOUT_MS, "max_frame_size": 4095}
            self._logic = isotp.TransportLayerLogic(self._recv_frame, self._send_frame, address,
                                                    error_handler=self._on_error, params=params)
        return self._logic

    # --- the medium
    def _on_frame(self, values: tuple, frame: Frame) -> None:  # the link's reader thread
        self._rx.put(frame)

    def _recv_frame(self, timeout: float) -> isotp.CanMessage | None:  # the stack's, on the calling thread
        try:
            frame = self._rx.get(timeout=timeout) if timeout > 0 else self._rx.get_nowait()
        except queue.Empty:
            return None
        import isotp  # loaded with the stack that calls this

        return isotp.CanMessage(arbitration_id=frame.arbitration_id, data=frame.data, dlc=len(frame.data))

    def _send_frame(self, msg: isotp.CanMessage) -> None:
        n = self.frames_sent
        self.frames_sent += 1
        if self.drop is not None and self.drop(n):
            self.frames_dropped += 1
            return
        self.link.send_encoded([(self._tx_id, bytes(msg.data))])

    def _on_error(self, error: Exception) -> None:
        # frames of an older, abandoned transfer arriving late: ISO 15765-2 says to ignore them
        if not isinstance(error, _stale()):
            self._errors.append(f"{type(error).__name__}: {error}")

    def _failure(self) -> str | None:
        if not self._errors:
            return None
        text = "; ".join(self._errors)
        self._errors.clear()
        return text

    # --- the two directions
    def receive(self, timeout_s: float, stop=None) -> bytes | None:
        """The next whole block; BlockTransferError if a frame is lost (ISO-TP's sequence number or its
        timeouts tell) or nothing whole arrives within ``timeout_s``; None once ``stop()`` is true (the
        device answered otherwise)."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._stack.process(rx_timeout=POLL_S)
            block = self._stack.recv()
            if block is not None:
                return bytes(block)
            if stop is not None and stop() and not self._stack.is_rx_active():
                return None
            failure = self._failure()
            if failure is not None:
                self._stack.reset()
                raise BlockTransferError(f"scope block lost on {self.link.name}: {failure}")
            if time.monotonic() > deadline:
                self._stack.reset()
                raise BlockTransferError(f"no whole scope block on {self.link.name} within {timeout_s:g} s")

    def send(self, block: bytes, timeout_s: float, cancel: threading.Event | None = None) -> None:
        """Send one block, paced by the receiver's flow control; BlockTransferError if the receiver stops
        answering, ``timeout_s`` passes, or ``cancel`` is set (a newer request supersedes this one)."""
        deadline = time.monotonic() + timeout_s
        self._stack.send(block)
        while self._stack.transmitting():
            self._stack.process(rx_timeout=0.0 if self._stack.is_tx_transmitting_cf() else POLL_S)
            failure = self._failure()
            if failure is not None or (cancel is not None and cancel.is_set()) or time.monotonic() > deadline:
                self._stack.reset()
                raise BlockTransferError(f"scope block not sent on {self.link.name}: "
                                         f"{failure or ('superseded' if cancel is not None and cancel.is_set() else 'timeout')}")

    def flush(self) -> None:
        """Forget frames received so far (a new request: what is left of an older block is not for it)."""
        while True:
            try:
                self._rx.get_nowait()
            except queue.Empty:
                break
        if self._logic is not None:  # none yet: nothing to forget
            self._logic.reset()
        self._errors.clear()

    def close(self) -> None:
        self.link.unsubscribe(self._rx_message, self._on_frame)
