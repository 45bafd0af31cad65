"""Errors the simulation backend raises for bad input (a fault plan, a parameter name or value)."""

from drivers.errors import ParameterError  # noqa: F401  (the parameter model is the wire's: drivers/dsp_params.py)


class SimError(Exception):
    """Root of the simulation backend's own errors; the CLI prints it as one line."""
