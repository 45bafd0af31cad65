"""Errors the simulation backend raises for bad input (a parameter name or value)."""


class SimError(Exception):
    """Root of the simulation backend's errors; the CLI prints it as one line."""


class ParameterError(SimError, ValueError):
    """A parameter name or value that is not valid; the message says which and what is expected."""
