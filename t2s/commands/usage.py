"""How a command refuses its input: one ``error:`` line on stderr, exit status 2.

A command raises :class:`UsageError` for a bad argument value or an output it cannot write
(``--out`` under a regular file, a read-only folder, a folder holding something else);
:func:`t2s.cli.main` prints it as one line, as it prints the project's other error types.
"""
from __future__ import annotations


class UsageError(ValueError):
    """A refused argument or output; printed by :func:`t2s.cli.main` as ``error: MESSAGE``
    (exit 2)."""


def raise_os_error(e: OSError, what: str = "") -> None:
    """Raise an OSError met while a command writes (a full disk, a folder turned read-only) as
    a UsageError ``[what: ]PATH: reason``; one of the project's own error types that is also
    an OSError (a missing weights file) is raised as it is, for :func:`t2s.cli.main`."""
    from ..cli import user_error_types  # lazy: t2s.cli imports the commands (a cycle)

    if isinstance(e, user_error_types()):
        raise e
    raise UsageError(f"{what}: {os_error_text(e)}" if what else os_error_text(e)) from None


def os_error_text(e: OSError) -> str:
    """``PATH: reason`` of an OSError (``[Errno 20] Not a directory: 'x'`` -> ``x: Not a
    directory``)."""
    if e.filename is not None and e.strerror:
        return f"{e.filename}: {e.strerror}"
    return str(e) or type(e).__name__
