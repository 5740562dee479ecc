"""A non-editable wheel holds all three packages (and every sub-package) plus the schema data."""
from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TOP = {"pipeline": "handpipe/pipeline", "stages": "handpipe/stages", "schemas": "handpipe/schemas"}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> zipfile.ZipFile:
    # Build with the project's own PEP 517 backend (the venv is made by uv and has no pip), from a copy of
    # the sources so the build leaves no build/ or *.egg-info in the work tree.
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md", *TOP):
        (shutil.copytree if (REPO / name).is_dir() else shutil.copy2)(REPO / name, src / name)
    out = tmp_path_factory.mktemp("wheel")
    r = subprocess.run([sys.executable, "-c", "import sys, setuptools.build_meta as b; print(b.build_wheel(sys.argv[1]))", str(out)],
                       cwd=src, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    whl = next(out.glob("handpipe-*.whl"))
    return zipfile.ZipFile(whl)


def test_wheel_contains_every_package_and_data(wheel):
    names = set(wheel.namelist())
    for src, dst in TOP.items():
        for init in (REPO / src).rglob("__init__.py"):
            rel = init.relative_to(REPO / src)
            assert f"{dst}/{rel.as_posix()}" in names, f"sub-package {init.parent} missing from the wheel: list it in pyproject.toml"
        for py in (REPO / src).rglob("*.py"):
            if "__pycache__" in py.parts:
                continue
            assert f"{dst}/{py.relative_to(REPO / src).as_posix()}" in names, f"{py} missing from the wheel"
    for data in (REPO / "schemas").rglob("*"):
        if data.is_file() and data.suffix in (".json", ".yaml"):
            assert f"handpipe/schemas/{data.relative_to(REPO / 'schemas').as_posix()}" in names, f"package data {data} missing"
    # no top-level handpipe/__init__.py: handpipe is an implicit namespace
    assert "handpipe/__init__.py" not in names
    eps = [n for n in names if n.endswith("entry_points.txt")]
    assert eps and "handpipe = handpipe.pipeline.cli:main" in wheel.read(eps[0]).decode()
