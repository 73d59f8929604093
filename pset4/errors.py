"""A user's mistake, as opposed to a bug: one line that names the file and the fix.

The ``pset4`` command prints a :class:`UserError` as that one line (no traceback) and
exits non-zero. Loaders raise the subclass that fits, so that callers who catch the
built-in exceptions (``FileNotFoundError``, ``ValueError``) keep working.
"""

from __future__ import annotations

from pathlib import Path


class UserError(Exception):
    """Something the user can fix: ``message`` about ``path``, fixed by running ``command``."""

    def __init__(self, message: str, *, path=None, command: str | None = None):
        self.message = message
        self.path = None if path is None else Path(path)
        self.command = command
        super().__init__(str(self))

    def __str__(self) -> str:
        where = f"{self.path}: " if self.path is not None else ""
        fix = f" (run `{self.command}`)" if self.command else ""
        return f"{where}{self.message}{fix}"


class MissingInputError(UserError, FileNotFoundError):
    """An input file that does not exist."""


class BadInputError(UserError, ValueError):
    """An input file that exists but cannot be used: corrupt, wrong shape, dtype or values."""


class UnwritableError(UserError, PermissionError):
    """A place the command must write to but cannot."""


class BadEnvironmentError(UserError, ValueError):
    """An environment variable of the project (``PSET4_ROOT``, ``PSET4_THREADS``,
    ``PSET4_FAST``) set to a value that cannot be used; the message says which values can."""


def raise_all(summary: str, problems) -> None:
    """Raise the one problem of ``problems``, or a :class:`UserErrors` of all of them
    (``summary`` first); nothing when there is none."""
    problems = list(problems)
    if len(problems) == 1:
        raise problems[0]
    if problems:
        raise UserErrors(summary, problems)


class UserErrors(UserError):
    """Several user errors found together (every input is checked before one is reported).

    ``errors`` keeps them in the order found; the text is ``summary`` followed by each
    one, separated by "; ", on one line.
    """

    def __init__(self, summary: str, errors):
        self.errors = list(errors)
        super().__init__(summary + ": " + "; ".join(str(e) for e in self.errors))
