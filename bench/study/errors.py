"""The error a study file that cannot run raises: it names the file and the key."""

from ..errors import BenchError


class StudyError(BenchError):
    """A study file that is malformed, names an unknown parameter or gives an impossible range."""
