"""Exceptions that the command line maps to the exit codes of the formats spec."""

from __future__ import annotations


class ArtsfmError(Exception):
    """Base class of every error artsfm raises on purpose."""


class InputError(ArtsfmError, ValueError):
    """Bad input (exit status 2): names the file, the line or key, and what is wrong.

    >>> str(InputError("obs.csv", "line 3", "column 'u' is not a number: 'abc'"))
    "obs.csv: line 3: column 'u' is not a number: 'abc'"
    """

    def __init__(self, source: str, where: str | None, what: str):
        self.source = str(source)
        self.where = where
        self.what = what
        parts = [self.source] + ([where] if where else []) + [what]
        super().__init__(": ".join(parts))


class EstimationError(ArtsfmError, RuntimeError):
    """The estimation failed as a whole (exit status 1)."""
