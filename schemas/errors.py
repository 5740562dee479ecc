"""Error types of every layer (they live at the bottom so stages and schemas can raise them).

Messages are one line saying where, what was expected and what was found.  Stages name their
*parameters* (``n_components=30`` or `` `layout` ``), never command-line flags: ``param`` lists the
parameters named, and the CLI (``handpipe.pipeline.errors.cli_message``) shows them as its flags.
"""
from __future__ import annotations


class HandpipeError(Exception):
    """A user-facing error; the CLI prints it as one line and exits with ``exit_code``."""

    exit_code = 1

    def __init__(self, message: str = "", *, param: str | tuple[str, ...] | None = None):
        super().__init__(message)
        self.param = param


class InputError(HandpipeError):
    """Bad input file/line/frame."""

    @classmethod
    def at(cls, path, line: int | None, expected: str, found: str, hint: str = "", *,
           param: str | tuple[str, ...] | None = None) -> "InputError":
        loc = f"{path}:{line}" if line is not None else f"{path}"
        msg = f"{loc}: expected {expected}, found {found}"
        if hint:
            msg += f" ({hint})"
        return cls(msg, param=param)


class TooManyBadRows(HandpipeError):
    """More rows were quarantined than ``max_bad_fraction`` allows."""


class SchemaError(HandpipeError, ValueError):
    """A table or data file does not match its schema (message names the column/field)."""
