"""Errors and warnings that name the offending file."""


class DataError(ValueError):
    """Bad input data: the message names the file (and line/field where known)."""


class DataWarning(UserWarning):
    """Recoverable problem with input data (dropped points, missing optional files)."""
