"""Errors of the residual loop. Every bad input raises one of these with a message naming the problem."""
from __future__ import annotations


class IdentError(ValueError):
    """Base class: the identification cannot proceed with this input."""


class MapError(IdentError):
    """The column map (MAP.toml) is malformed: unknown signal, unknown unit, missing key."""


class DataError(IdentError):
    """The log is unusable: missing column, non-monotonic time, NaN, too short, unreadable."""


class PlantError(IdentError):
    """The plant cannot be loaded or does not fit the data (unknown name, bad model file)."""


class DataWarning(UserWarning):
    """Something in a log was read with an assumption (e.g. an unnamed trailing field ignored)."""
