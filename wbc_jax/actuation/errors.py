"""Typed exceptions of the actuation code (raised on the host, with the offending names)."""

from wbc_jax.errors import WbcError

__all__ = ["ParameterFileError", "RobotMismatchError", "MissingMotorsError", "UnidentifiedCoefficientError"]


class ParameterFileError(WbcError, ValueError):
    """A motor-parameter file is missing, unreadable, of an unknown format/version, or invalid."""


class RobotMismatchError(ParameterFileError):
    """A motor-parameter file was written for another robot."""


class MissingMotorsError(ParameterFileError):
    """Motors asked for are not in a motor-parameter file."""

    def __init__(self, message, missing):
        self.missing = tuple(missing)
        super().__init__(message)


class UnidentifiedCoefficientError(ParameterFileError):
    """A coefficient asked for was recorded as unidentified (with its reason) and no fallback was given."""
