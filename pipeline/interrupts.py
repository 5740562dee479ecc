"""Ctrl-C and SIGTERM that library code swallowed are not lost.

The command's handler raises ``KeyboardInterrupt`` as Python's own does, and also sets a latch.  Some library
code catches the exception and carries on: Cython's module initialisation runs Python source to register its
types with ``collections.abc`` and ignores any error there, so a Ctrl-C that lands while scipy imports one of
its Cython modules vanished, and the command ran to the end and committed (1 run in ~40 of
``tests/test_faults.py::test_ctrl_c_with_worker_processes_is_one_line``).  ``check`` raises the interrupt again
where handpipe can still stop cleanly: between partition tasks and before the commit."""
from __future__ import annotations

import signal
from contextlib import contextmanager
from typing import Any, Iterator

_PENDING = False
_DEFER = 0


def on_signal(signum: int, frame: Any) -> None:  # noqa: ARG001 — signal handler signature
    global _PENDING
    again = _PENDING
    _PENDING = True
    if not _DEFER or again:   # inside ``deferred``: the latch only, unless it is the second Ctrl-C
        raise KeyboardInterrupt


@contextmanager
def deferred() -> Iterator[None]:
    """Inside, a Ctrl-C / SIGTERM only sets the latch (a second one raises at once); ``check`` raises it where the
    code can stop, and it is raised on leaving.  For code that a KeyboardInterrupt at an arbitrary bytecode breaks:
    a Dask cluster starting, running and closing (it landed in weakref and tornado callbacks, which printed
    "Exception ignored in …" or an ERROR traceback after the one-line message: 4 runs in 16 of
    ``tests/test_faults.py``'s Dask Ctrl-C test); the command's loop over the tasks checks after each one."""
    global _DEFER
    _DEFER += 1
    try:
        yield
    finally:
        _DEFER -= 1
    check()


def pending() -> bool:
    return _PENDING


def check() -> None:
    """Raise ``KeyboardInterrupt`` if a Ctrl-C / SIGTERM came and was swallowed on its way up."""
    if _PENDING:
        raise KeyboardInterrupt


def clear() -> None:
    global _PENDING
    _PENDING = False


def install() -> dict[int, Any] | None:
    """Our handler for SIGINT and SIGTERM (the main thread only: embedded use leaves signals alone); returns the
    previous handlers for ``restore``.  A SIGINT ignored from the start (a command started in the background by a
    shell) stays ignored."""
    clear()
    try:
        sigs = [signal.SIGTERM] + ([signal.SIGINT] if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN else [])
        return {s: signal.signal(s, on_signal) for s in sigs}
    except ValueError:  # not the main thread
        return None


def restore(prev: dict[int, Any] | None) -> None:
    for s, h in (prev or {}).items():
        signal.signal(s, h)
