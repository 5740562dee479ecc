"""Layers run one way: pipeline/ -> stages/ -> schemas/.  A static walk of every import (no module is
imported, so an import inside a function counts as much as one at the top)."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# package -> folder (pyproject's package-dir)
FOLDERS = {"handpipe.stages": ROOT / "stages", "handpipe.schemas": ROOT / "schemas", "handpipe.pipeline": ROOT / "pipeline"}
BELOW = {"handpipe.stages": ("handpipe.pipeline",), "handpipe.schemas": ("handpipe.pipeline", "handpipe.stages")}


def _module_name(package: str, path: Path) -> str:
    rel = path.relative_to(FOLDERS[package]).with_suffix("")
    parts = [p for p in rel.parts if p != "__init__"]
    return ".".join([package, *parts])


def imports_of(package: str, path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in ``path``, relative ones resolved."""
    mod = _module_name(package, path)
    pkg_parts = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg_parts[: len(pkg_parts) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.append((node.lineno, name))
            # `from handpipe import pipeline` imports the package too
            out += [(node.lineno, f"{name}.{a.name}") for a in node.names]
    return out


def upward_imports(package: str) -> tuple[int, list[str]]:
    files = sorted(FOLDERS[package].rglob("*.py"))
    bad = []
    for f in files:
        for line, name in imports_of(package, f):
            if any(name == up or name.startswith(up + ".") for up in BELOW[package]):
                bad.append(f"{f.relative_to(ROOT)}:{line}: imports {name}")
    return len(files), bad


def test_stages_import_nothing_from_pipeline():
    n, bad = upward_imports("handpipe.stages")
    assert n >= 30, f"found only {n} stage modules: is the walk looking in the right folder?"
    assert not bad, "stages must not import the pipeline layer:\n" + "\n".join(bad)


def test_schemas_import_nothing_from_stages_or_pipeline():
    n, bad = upward_imports("handpipe.schemas")
    assert n >= 2, f"found only {n} schema modules"
    assert not bad, "schemas must not import stages or pipeline:\n" + "\n".join(bad)


def test_the_walk_sees_relative_and_nested_imports(tmp_path, monkeypatch):
    # the checker itself: a relative import from stages/rgbd reaching the pipeline, inside a function
    fake = tmp_path / "stages"
    (fake / "rgbd").mkdir(parents=True)
    (fake / "rgbd" / "x.py").write_text("def f():\n    from ...pipeline import io\n    from handpipe import pipeline\n")
    monkeypatch.setitem(FOLDERS, "handpipe.stages", fake)
    names = [n for _, n in imports_of("handpipe.stages", fake / "rgbd" / "x.py")]
    assert "handpipe.pipeline.io" in names and "handpipe.pipeline" in names


def test_a_stage_reading_an_undeclared_table_fails(tmp_path, declared_inputs_only):
    """The catalog's inputs are enforced: by the runner (input_tables) and, in tests, on every table read."""
    import pytest

    from handpipe.pipeline import io, runner

    ds = tmp_path / "ds"
    subjects = ds / "subjects" / "subjects.parquet"
    with pytest.raises(RuntimeError, match=r"fit.workspace reads undeclared tables \['subjects'\]"):
        runner.run_stage("fit.workspace", ds, {}, [], dict, input_tables=["subjects"])
    io.scan_batches(subjects, ["subject"], 10)  # recorded on the call; fit.workspace declares no inputs
    with pytest.raises(pytest.fail.Exception, match="fit.workspace read table subjects"):
        runner.run_stage("fit.workspace", ds, {}, [], dict)
    declared_inputs_only.clear()
    io.scan_batches(subjects, ["subject"], 10)  # fit.retarget declares subjects: fine
    assert runner.run_stage("fit.retarget", ds, {}, [], dict, path_vars={"robot": "x"}).rows == {}
