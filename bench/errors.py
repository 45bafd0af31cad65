"""The errors the CLI reports as one line (no traceback unless --debug).

Each layer's error module imports nothing heavy, so that the CLI can know them at start-up.
"""

import sys

from drivers.errors import DriverError
from profiles.errors import ProfileError


class BenchError(Exception):
    """Root of the application's own errors."""


# sim_backend's own errors (a fault plan's; its parameter errors are the drivers' ParameterError) are turned
# into a BenchError where bench calls it, so that a run on the bench never imports the simulator
USER_ERRORS = (BenchError, ProfileError, DriverError)


def user_errors() -> tuple[type[Exception], ...]:
    """USER_ERRORS, and the simulator's own if it was imported (only then can one be raised): a command
    that calls sim_backend without turning its error into a BenchError still prints one line."""
    sim_errors = sys.modules.get("sim_backend.errors")
    return USER_ERRORS + ((sim_errors.SimError,) if sim_errors is not None else ())
