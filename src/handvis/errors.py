"""Errors that users can cause, one type per kind.

Every message names the file (when there is one) and the field, so a user can
fix the input without reading a traceback. The command line prints these
messages and exits with status 2; everything else is a bug and keeps its
traceback.
"""
from __future__ import annotations

from pathlib import Path


class HandvisError(Exception):
    """Base class for every error a user can cause and fix."""

    def __init__(self, message: str, *, path: str | Path | None = None, field: str | None = None):
        self.path = None if path is None else str(path)
        self.field = field
        where = []
        if self.path is not None:
            where.append(self.path)
        if field is not None:
            where.append(f"field '{field}'")
        prefix = (": ".join(where) + ": ") if where else ""
        super().__init__(prefix + message)


class CheckpointError(HandvisError):
    """A checkpoint is missing, truncated, for another model, or has wrong keys."""


class WeightsNotFoundError(CheckpointError):
    """A named weight file is not available locally (and could not be downloaded)."""


class UnsafeCheckpointError(CheckpointError):
    """A pickled checkpoint needs full unpickling (code execution) to load."""


class AnnotationError(HandvisError):
    """An annotation file is malformed (bad JSON, wrong lengths, degenerate boxes)."""


class ImageReadError(HandvisError):
    """An image or video cannot be read or decoded."""


class BoxError(HandvisError):
    """A hand box is degenerate, non-finite, or entirely outside the image."""


class CalibrationError(HandvisError):
    """Camera parameters are malformed, non-finite or inconsistent in shape."""


class ConfigError(HandvisError):
    """A configuration file or a key=value override is invalid."""


class ArgumentError(ConfigError, ValueError, TypeError):
    """A Python API argument of the wrong type or an absurd value (``min_views="two"``, ``batch_size=-1``).

    Also a ValueError and a TypeError: what such an argument raised before it was checked, so code
    that caught those keeps working.
    """


class CacheMismatchError(HandvisError):
    """A feature cache was made with other settings than the ones requested."""


class ShapeError(HandvisError, ValueError):
    """Array arguments have inconsistent shapes."""


class HandvisWarning(UserWarning):
    """Something a user should know that does not stop the work (the command line prints it on one
    line: ``handvis VERB: warning: ...``)."""
