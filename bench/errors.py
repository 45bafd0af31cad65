"""The errors the CLI reports as one line (no traceback unless --debug).

Each layer's error module imports nothing heavy, so that the CLI can know them at start-up.
"""

from drivers.errors import DriverError
from profiles.errors import ProfileError
from sim_backend.errors import SimError


class BenchError(Exception):
    """Root of the application's own errors."""


USER_ERRORS = (BenchError, ProfileError, SimError, DriverError)
