"""Where a device is: a frozen description of a transport (CAN interface and channel, or serial port), and its opener.

Kept apart from the transports themselves (labgrid's resource/driver split): configuration files
and CLI options produce a :class:`TransportSpec`; :func:`open_transport` makes the transport.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from .errors import TransportError

KINDS = ("can", "serial")


@dataclass(frozen=True)
class TransportSpec:
    kind: str = "can"  # one of KINDS
    interface: str = "virtual"  # python-can interface name (can)
    channel: str = "ema-bench"  # python-can channel (can)
    bitrate: int = 1_000_000  # can
    fd: bool = False  # can: CAN FD frames (the protocol fits classic CAN; FD is for adapters that need it)
    port: str = ""  # serial: device path or pyserial URL
    baudrate: int = 921_600  # serial
    # passed on to can.Bus / pyserial; given as a mapping, held as sorted (name, value) pairs, so that the
    # frozen spec is immutable and hashable all through
    options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        pairs = self.options.items() if isinstance(self.options, Mapping) else self.options
        object.__setattr__(self, "options", tuple(sorted((str(k), v) for k, v in pairs)))
        if self.kind not in KINDS:
            raise TransportError(f"expected transport kind one of {', '.join(KINDS)}, but got '{self.kind}'")
        if self.kind == "serial" and not self.port:
            raise TransportError("a serial transport needs a port (e.g. /dev/ttyUSB0)")

    def describe(self) -> str:
        if self.kind == "serial":
            return f"serial {self.port} @ {self.baudrate} Bd"
        return f"CAN {self.interface}:{self.channel} @ {self.bitrate} bit/s{' FD' if self.fd else ''}"

    def same_medium(self, other: "TransportSpec") -> bool:
        """Two devices on one CAN bus share one transport (one adapter cannot be opened twice)."""
        return self.kind == other.kind == "can" and (self.interface, self.channel) == (other.interface, other.channel)


def open_transport(spec: TransportSpec):
    """The transport a spec describes; import errors and open errors are one-line TransportErrors."""
    if spec.kind == "serial":
        from .serial_transport import SerialTransport

        return SerialTransport(spec.port, baudrate=spec.baudrate, **dict(spec.options))
    from .can_transport import CanTransport

    options = dict(spec.options)
    if spec.interface == "virtual":
        options.pop("bitrate", None)
        return CanTransport(spec.interface, spec.channel, fd=spec.fd, **options)
    if spec.interface == "slcan":
        options.setdefault("sleep_after_open", 0.0)
    return CanTransport(spec.interface, spec.channel, bitrate=spec.bitrate, fd=spec.fd, **options)
