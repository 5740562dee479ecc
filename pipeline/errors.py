"""Errors the CLI turns into one line and a non-zero exit."""
from __future__ import annotations


class HandpipeError(Exception):
    """A user-facing error: the message is one line saying where, what was expected and what was found."""

    exit_code = 1


class InputError(HandpipeError):
    """Bad input file/line/frame."""

    @classmethod
    def at(cls, path, line: int | None, expected: str, found: str, hint: str = "") -> "InputError":
        loc = f"{path}:{line}" if line is not None else f"{path}"
        msg = f"{loc}: expected {expected}, found {found}"
        if hint:
            msg += f" ({hint})"
        return cls(msg)


class TooManyBadRows(HandpipeError):
    """More rows were quarantined than --max-bad-fraction allows."""
