"""The errors the CLI reports as one line (no traceback unless --debug).

Each layer's error module imports nothing heavy, so that the CLI can know them at start-up.
"""

from drivers.errors import DriverError
from profiles.errors import ProfileError


class BenchError(Exception):
    """Root of the application's own errors."""


# sim_backend's own errors (a fault plan's; its parameter errors are the drivers' ParameterError) are turned
# into a BenchError where bench calls it, so that a run on the bench never imports the simulator
USER_ERRORS = (BenchError, ProfileError, DriverError)
