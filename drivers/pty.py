"""Pseudo-terminals as serial lines, for the simulation backend and tests (no hardware, no socat).

:func:`open_pty` returns the master end as a :class:`PtyPort` (the small part of pyserial's
interface that :class:`~drivers.serial_transport.SerialTransport` uses) and the slave's path,
which any program opens as a serial port (pyserial, python-can's slcan).
"""

from __future__ import annotations

import fcntl
import os
import select
import struct
import termios
import tty


class PtyPort:
    """The master side of a pseudo-terminal, read and written like a pyserial port."""

    def __init__(self, master_fd: int, slave_fd: int, slave_path: str):
        self._fd = master_fd
        self._slave_fd = slave_fd  # held open so the master never sees EIO while the far end reopens
        self.slave_path = slave_path
        self.timeout: float | None = 0.05
        self.is_open = True

    @property
    def master_fd(self) -> int:
        return self._fd

    @property
    def slave_fd(self) -> int:
        """Held open by whoever owns the master, so that it can be handed on with it (bench/device_process.py)."""
        return self._slave_fd

    @property
    def in_waiting(self) -> int:
        return struct.unpack("I", fcntl.ioctl(self._fd, termios.FIONREAD, b"\0\0\0\0"))[0]

    @property
    def out_waiting(self) -> int:
        """Bytes written here that the far end has not read yet (as pyserial's ``out_waiting``)."""
        return struct.unpack("I", fcntl.ioctl(self._slave_fd, termios.FIONREAD, b"\0\0\0\0"))[0]

    def read(self, size: int = 1) -> bytes:
        if not self.is_open:
            return b""
        readable, _, _ = select.select([self._fd], [], [], self.timeout)
        if not readable:
            return b""
        try:
            return os.read(self._fd, max(size, 1))
        except OSError:
            return b""

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            try:
                view = view[os.write(self._fd, view):]
            except BlockingIOError:
                _, writable, _ = select.select([], [self._fd], [], 1.0)
                if not writable:
                    raise OSError("pseudo-terminal write blocked for 1 s: is the far end reading?") from None
        return len(data)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self.is_open:
            self.is_open = False
            os.close(self._fd)
            os.close(self._slave_fd)


def open_pty() -> PtyPort:
    """A raw pseudo-terminal: no echo, no line editing, 8-bit clean."""
    master, slave = os.openpty()
    tty.setraw(slave, termios.TCSANOW)
    tty.setraw(master, termios.TCSANOW)
    os.set_blocking(master, False)
    return PtyPort(master, slave, os.ttyname(slave))
