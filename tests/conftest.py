"""Shared fixtures.  Real third-party files live in ../shared/data (not in the repo): tests that
need them use the ``shared_data`` fixture and skip cleanly when it is absent."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("HANDPIPE_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real third-party data not found at {SHARED_DATA} (set HANDPIPE_SHARED_DATA)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


def run_cli(*args: str) -> tuple[int, str, str]:
    """Run the handpipe CLI in-process; returns (exit code, stdout, stderr)."""
    import contextlib
    import io as _io

    from handpipe.pipeline import cli, ui

    out, err = _io.StringIO(), _io.StringIO()
    old_out, old_err = ui.out.file, ui.console.file
    ui.out.file, ui.console.file = out, err
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = cli.main(list(args))
    finally:
        ui.out.file, ui.console.file = old_out, old_err
    return code, out.getvalue(), err.getvalue()
