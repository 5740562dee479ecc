"""Console output shared by all commands: --quiet / --verbose, progress bars."""
from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from typing import TYPE_CHECKING, Iterator

if TYPE_CHECKING:  # rich is imported when something is printed to a terminal (start-up time)
    from rich.console import Console
    from rich.progress import Progress
_level = 1  # 0 quiet, 1 normal, 2 verbose


class Stream:
    """Messages (stderr) or results (stdout).  Plain text to a file or pipe is written as it is: no rich import
    (0.03-0.04 s of every command that prints), and no hard wrap at 80 columns, which broke the paths that
    scripts read from the output; a terminal, styles and tables (rich renderables) go through a rich Console."""

    def __init__(self, stderr: bool) -> None:
        self._stderr = stderr
        self._file = None
        self._rich: "Console | None" = None

    @property
    def file(self):
        return self._file if self._file is not None else (sys.stderr if self._stderr else sys.stdout)

    @file.setter
    def file(self, f) -> None:
        self._file = f
        if self._rich is not None:
            self._rich.file = f

    @property
    def rich(self) -> "Console":
        if self._rich is None:
            from rich.console import Console

            # no markup and no emoji codes: paths and file contents in messages are printed as they are ("[x]", ":x:")
            self._rich = Console(stderr=self._stderr, file=self._file, highlight=False, markup=False, emoji=False)
        return self._rich

    @property
    def is_terminal(self) -> bool:
        return not self._plain() and self.rich.is_terminal

    def _plain(self) -> bool:
        if os.environ.get("FORCE_COLOR") or os.environ.get("TTY_COMPATIBLE"):   # rich's own switches: its output
            return False
        try:
            return not self.file.isatty()
        except (AttributeError, ValueError):
            return True

    def print(self, *objects, style=None, end: str = "\n", highlight=None, soft_wrap=None, **kw) -> None:
        if not kw and all(isinstance(o, str) for o in objects) and self._plain():
            self.file.write(" ".join(objects) + end)
            return
        self.rich.print(*objects, style=style, end=end, highlight=highlight, soft_wrap=soft_wrap, **kw)

    def print_json(self, *args, **kw) -> None:
        self.rich.print_json(*args, **kw)


console = Stream(stderr=True)   # messages, progress: stderr
out = Stream(stderr=False)      # results (tables, paths): stdout


def _c() -> Stream:
    return console


def set_level(quiet: bool, verbose: bool) -> None:
    global _level
    _level = 0 if quiet else (2 if verbose else 1)


def level() -> int:
    return _level


def info(msg: str) -> None:
    if _level >= 1:
        _c().print(msg)


def detail(msg: str) -> None:
    if _level >= 2:
        _c().print(msg, style="dim")


def warn(msg: str) -> None:
    _c().print("warning:", style="yellow", end=" ")
    _c().print(msg)


class _NullProgress:
    def advance(self, n: int = 1) -> None:
        pass

    def update_total(self, total: int) -> None:
        pass


class _Bar:
    def __init__(self, progress: "Progress", task) -> None:
        self._p, self._t = progress, task

    def advance(self, n: int = 1) -> None:
        self._p.advance(self._t, n)

    def update_total(self, total: int) -> None:
        self._p.update(self._t, total=total)


@contextmanager
def progress(description: str, total: int | None) -> Iterator[_Bar | _NullProgress]:
    """A rich progress bar (hidden with --quiet or when not on a terminal)."""
    if _level == 0 or not _c().is_terminal:
        yield _NullProgress()
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TimeRemainingColumn(), console=_c().rich, transient=True) as p:
        yield _Bar(p, p.add_task(description, total=total))
