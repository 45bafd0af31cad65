"""Errors for bad profile files: each names the file and the key, and says what was expected."""


class ProfileError(ValueError):
    """A profile that cannot be loaded or is not valid."""
