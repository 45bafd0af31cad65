"""The host end of the wire's errors: one root, so that the CLI can turn any of them into one line."""

from __future__ import annotations


class DriverError(Exception):
    """Root of every error raised by ``drivers``."""


class CodecError(DriverError, ValueError):
    """A frame or a value that the message catalogue cannot encode or decode."""


class ParameterError(DriverError, ValueError):
    """A parameter name or value that is not valid; the message says which and what is expected."""


class TransportError(DriverError):
    """A transport that cannot be opened, or was closed under the caller."""


class DeviceTimeoutError(DriverError, TimeoutError):
    """A device did not answer in time."""


class ProtocolError(DriverError):
    """A device answered, but not as the protocol says (wrong version, wrong type, bad readback)."""


class DeviceError(DriverError):
    """A device refused a request or reported a fault; ``code`` is the device's own code name."""

    def __init__(self, message: str, code: str | None = None):
        super().__init__(message)
        self.code = code
