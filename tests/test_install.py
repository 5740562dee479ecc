"""The install is what was tested: uv.lock, honest version ranges, and a manifest that records versions and code."""
from __future__ import annotations

import os
import re
import tomllib
from importlib import metadata
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from handpipe.pipeline import runner
from handpipe.schemas import HUMAN24_JOINTS

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())


def _name(req: str) -> str:
    return re.split(r"[\s;<>=!~\[(]", req, maxsplit=1)[0]


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _lock() -> dict:
    return tomllib.loads((REPO / "uv.lock").read_text())


def test_lock_matches_pyproject():
    """uv.lock was made from this pyproject: same requires-python, same direct requirements and extras."""
    lock = _lock()
    assert lock["requires-python"] == PYPROJECT["project"]["requires-python"]
    me = next(p for p in lock["package"] if p["name"] == "handpipe")
    locked = sorted(_norm(r["name"]) for r in me["metadata"]["requires-dist"] if "marker" not in r or "extra ==" not in r["marker"])
    declared = sorted(_norm(_name(r)) for r in PYPROJECT["project"]["dependencies"])
    assert locked == declared, "pyproject.toml changed after uv.lock was made: run `make lock`"
    assert set(me["metadata"].get("provides-extras", [])) == set(PYPROJECT["project"].get("optional-dependencies", {}))
    # torch (and so dex-retargeting, the benchmark's peer) stays out of the default lock
    assert not any(p["name"] == "torch" for p in lock["package"])


@pytest.mark.skipif(os.environ.get("HANDPIPE_TEST_LATEST") == "1", reason="make test-latest runs newer versions on purpose")
def test_installed_versions_are_the_locked_ones():
    """The suite runs with exactly the versions in uv.lock (a drifted environment would test something else)."""
    pins: dict[str, set[str]] = {}
    for p in _lock()["package"]:
        pins.setdefault(_norm(p["name"]), set()).add(p.get("version", ""))
    checked = 0
    for req in PYPROJECT["project"]["dependencies"] + PYPROJECT["project"]["optional-dependencies"]["test"]:
        name = _norm(_name(req))
        assert metadata.version(name) in pins[name], f"{name} {metadata.version(name)} is installed, uv.lock pins {pins[name]}"
        checked += 1
    assert checked >= 19


def test_python_and_rerun_ranges_are_the_tested_ones():
    assert PYPROJECT["project"]["requires-python"] == ">=3.11"  # tomllib
    rerun = next(r for r in PYPROJECT["project"]["dependencies"] if _name(r) == "rerun-sdk")
    lo, hi = re.search(r">=\s*([\d.]+)", rerun).group(1), re.search(r"<\s*([\d.]+)", rerun).group(1)
    locked = next(p["version"] for p in _lock()["package"] if p["name"] == "rerun-sdk")
    # the upper bound stops below the next minor: Rerun's API and .rrd format change between minors
    assert locked.split(".")[:2] == lo.split(".")[:2] and int(hi.split(".")[1]) == int(lo.split(".")[1]) + 1


def test_manifest_records_every_runtime_dependency():
    deps = runner.dependency_versions()
    for req in PYPROJECT["project"]["dependencies"]:
        assert _name(req) in deps, f"{_name(req)} is a dependency but the manifest does not record its version"
    assert {"isal", "pyspng", "h5py", "rerun-sdk"} <= set(deps) and deps["python"].count(".") == 2


def test_tree_hash_sees_every_edit(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x.py").write_text("print(1)\n")
    (tmp_path / "a" / "d.json").write_text("{}")
    h0 = runner.tree_hash({"p": tmp_path / "a"})
    assert runner.tree_hash({"p": tmp_path / "a"}) == h0
    (tmp_path / "a" / "x.py").write_text("print(2)\n")
    h1 = runner.tree_hash({"p": tmp_path / "a"})
    (tmp_path / "a" / "new.py").write_text("")
    h2 = runner.tree_hash({"p": tmp_path / "a"})
    (tmp_path / "a" / "new.py").rename(tmp_path / "a" / "renamed.py")
    h3 = runner.tree_hash({"p": tmp_path / "a"})
    assert len({h0, h1, h2, h3}) == 4
    # compiled caches are not code
    (tmp_path / "a" / "__pycache__").mkdir()
    (tmp_path / "a" / "__pycache__" / "x.cpython-311.pyc").write_bytes(b"\0")
    assert runner.tree_hash({"p": tmp_path / "a"}) == h3


def test_source_hash_covers_the_installed_packages():
    h = runner.source_hash()
    assert re.fullmatch(r"[0-9a-f]{64}", h)
    import handpipe.stages as st

    roots = {m: Path(__import__(m, fromlist=["_"]).__file__).parent for m in ("handpipe.pipeline", "handpipe.stages", "handpipe.schemas")}
    assert runner.tree_hash(roots) == h and (Path(st.__file__).parent / "synergies.py").is_file()


def _glove_df(n=6):
    d = {"subject": ["S01"] * n, "session": ["1"] * n, "trial": ["t1"] * n, "frame": np.arange(n),
         "t": np.arange(n) / 100.0, "grasp": [None] * n, "object": [None] * n, "phase": ["rest"] * n}
    for j in HUMAN24_JOINTS + ("wrist_fe", "wrist_aa"):
        d[j] = np.zeros(n)
    d["estimated"] = [""] * n
    return pd.DataFrame(d)


def test_edited_code_reruns_a_stage(tmp_path, monkeypatch):
    """An unchanged rerun is skipped only while handpipe's code is unchanged too (not just its version string)."""
    src = tmp_path / "in.txt"
    src.write_text("x")
    ds = tmp_path / "ds"
    calls = []

    def compute():
        calls.append(1)
        return {"glove": _glove_df()}

    runner.run_stage("ingest.glove", ds, {}, [src], compute)
    assert runner.run_stage("ingest.glove", ds, {}, [src], compute).skipped
    monkeypatch.setattr(runner, "_SOURCE_HASH", "0" * 64)  # as after an edit of a stage module
    assert not runner.run_stage("ingest.glove", ds, {}, [src], compute).skipped and len(calls) == 2
    last = runner.load_manifest(ds)["runs"][-1]
    assert last["handpipe_source_sha256"] == "0" * 64 and last["dependencies"]["pyspng"]
