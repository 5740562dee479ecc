"""Table I/O and the stage runner: schemas in metadata, atomic writes, skip-if-unchanged, manifest."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from handpipe.pipeline import io, runner
from handpipe.schemas import SchemaError, load_table_schema


@pytest.fixture
def _glove_df(glove_rows):
    """``_glove_df(n=10, subject="S01")``: random joint angles in a glove table."""
    def make(n=10, subject="S01"):
        v = np.random.default_rng(0).normal(size=(26, n))  # the 24 joints, then the wrist
        return glove_rows(v[:24].T, subject=subject, rate=100.0, phase="rest", wrist=v[24:].T)
    return make

def test_write_read_partitioned_roundtrip(_glove_df, tmp_path):
    df = pd.concat([_glove_df(5, "S01"), _glove_df(7, "S02")], ignore_index=True)
    io.write_table(tmp_path / "glove", df, "glove")
    assert (tmp_path / "glove" / "subject=S01" / "session=1").is_dir()
    back = io.read_table(tmp_path / "glove")
    assert len(back) == 12 and list(back.columns) == list(load_table_schema("glove").column_names)
    assert back["frame"].dtype == np.int64
    # plain pandas reads it too, and the schema (with units) is in the metadata
    assert len(pd.read_parquet(tmp_path / "glove")) == 12
    meta = io.table_metadata(tmp_path / "glove")
    assert meta["schema"]["units"]["t"] == "s" and meta["schema"]["units"]["index_pip"] == "rad"


def test_schema_errors_name_the_column(_glove_df, tmp_path):
    df = _glove_df().drop(columns=["index_pip"])
    with pytest.raises(SchemaError, match="index_pip"):
        io.write_table(tmp_path / "glove", df, "glove")
    df = _glove_df()
    df["t"] = "x"
    with pytest.raises(SchemaError, match="'t'"):
        io.write_table(tmp_path / "g.parquet", df, "glove")
    assert not any(tmp_path.iterdir()), "nothing half-written"


def test_runner_skips_unchanged_and_force_reruns(_glove_df, tmp_path):
    src = tmp_path / "in.txt"
    src.write_text("x")
    calls = []

    def compute():
        calls.append(1)
        return {"glove": _glove_df(), "glove_quarantine": pd.DataFrame({"source": [], "line": [], "reason": [], "content": []})}

    ds = tmp_path / "ds"
    r1 = runner.run_stage("ingest.glove", ds, {"a": 1}, [src], compute)
    assert not r1.skipped and r1.rows["glove"] == 10
    r2 = runner.run_stage("ingest.glove", ds, {"a": 1}, [src], compute)
    assert r2.skipped and len(calls) == 1
    r3 = runner.run_stage("ingest.glove", ds, {"a": 2}, [src], compute)
    assert not r3.skipped and len(calls) == 2
    src.write_text("y")
    assert not runner.run_stage("ingest.glove", ds, {"a": 2}, [src], compute).skipped
    assert runner.run_stage("ingest.glove", ds, {"a": 2}, [src], compute, force=True).skipped is False
    m = json.loads((ds / "manifest.json").read_text())
    assert len(m["runs"]) == 4
    rec = m["runs"][-1]
    assert rec["inputs"][0]["sha256"] and rec["inputs"][0]["size"] == 1
    assert rec["outputs"]["glove"]["rows"] == 10 and "numpy" in rec["dependencies"]


def test_crash_leaves_previous_outputs_and_manifest(_glove_df, tmp_path):
    src = tmp_path / "in.txt"
    src.write_text("x")
    ds = tmp_path / "ds"
    runner.run_stage("ingest.glove", ds, {}, [src], lambda: {"glove": _glove_df(3)})
    before = (ds / "manifest.json").read_text()

    def bad():
        df = _glove_df(4)
        df["t"] = "not a number"  # fails schema validation while writing
        return {"glove": _glove_df(4), "glove_sensors": df}

    with pytest.raises(SchemaError):
        runner.run_stage("ingest.glove", ds, {"b": 1}, [src], bad)
    assert (ds / "manifest.json").read_text() == before
    assert len(io.read_table(ds / "glove")) == 3
    assert not (ds / runner.TMP_DIR).exists()


def test_tables_readable_by_duckdb_and_polars(_glove_df, tmp_path):
    duckdb = pytest.importorskip("duckdb")
    pl = pytest.importorskip("polars")
    df = pd.concat([_glove_df(5, "S01"), _glove_df(7, "S02")], ignore_index=True)
    io.write_table(tmp_path / "glove", df, "glove")
    n = duckdb.sql(f"select count(*), count(distinct subject) from read_parquet('{tmp_path}/glove/**/*.parquet', hive_partitioning=true)").fetchall()[0]
    assert n == (12, 2)
    p = pl.read_parquet(str(tmp_path / "glove" / "**" / "*.parquet"), hive_partitioning=True)
    assert p.height == 12 and set(p["subject"].unique().to_list()) == {"S01", "S02"}


def test_conform_ignores_the_frame_index(tmp_path):
    q = pd.DataFrame({"source": ["a", "b", "c"], "line": [1, 2, 3], "reason": ["r"] * 3, "content": ["x"] * 3}, index=[5, 6, 7])
    io.write_table(tmp_path / "q.parquet", q, "quarantine")
    back = io.read_table(tmp_path / "q.parquet")
    assert back["source"].tolist() == ["a", "b", "c"] and back["line"].tolist() == [1, 2, 3]


def test_prehashed_inputs_are_the_hashes_of_the_files_run_stage_sees(_glove_df, tmp_path, monkeypatch):
    """prehash starts hashing early; run_stage takes those records, but hashes a file again if it changed since
    (or vanished and came back), so the manifest always holds the hash of the file as the stage found it."""
    import hashlib
    import os

    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_bytes(b"x" * 5_000_000)
    b.write_bytes(b"first")
    monkeypatch.setattr(runner, "_PREHASHED", {})   # (commands of other tests that stopped early leave theirs)
    runner.prehash([a, b, tmp_path / "missing.txt", tmp_path])   # files only; a missing one is left to the stage
    assert sorted(runner._PREHASHED) == sorted(str(p.resolve()) for p in (a, b))
    runner._PREHASHED[str(b.resolve())][0].result()   # b hashed as it was, then changed
    b.write_bytes(b"second, longer")
    os.utime(b, ns=(1, 1))

    def compute():
        return {"glove": _glove_df(), "glove_quarantine": pd.DataFrame({"source": [], "line": [], "reason": [], "content": []})}

    runner.run_stage("ingest.glove", tmp_path / "ds", {}, [a, b], compute)
    rec = json.loads((tmp_path / "ds" / "manifest.json").read_text())["runs"][-1]["inputs"]
    assert [r["sha256"] for r in rec] == [hashlib.sha256(p.read_bytes()).hexdigest() for p in (a, b)]
    assert rec[1]["size"] == len(b"second, longer") and not runner._PREHASHED


def test_recorded_versions_are_importlib_metadatas():
    """The manifest's versions come from the dist-info directory names (one listing per sys.path entry), and must
    be exactly what importlib.metadata reports for handpipe and every declared runtime dependency."""
    from importlib import metadata

    from handpipe.pipeline import runner

    deps = runner.dependency_versions()
    assert runner.handpipe_version() == metadata.version("handpipe")
    declared = sorted({r.split(";")[0].split("[")[0].split(">")[0].split("<")[0].split("=")[0].strip()
                       for r in metadata.requires("handpipe") if "extra ==" not in r})
    assert sorted(k for k in deps if k != "python") == declared
    assert all(deps[d] == metadata.version(d) for d in declared)


# ------------------------------------------------------------------ a writer that waited for the lock
def _other_writer_commits(ds, src, df):
    """Another process commits a new glove table into ``ds`` (this process's pin is taken out of the way and put back,
    as tests/test_snapshot.py does): what happens to a writer waiting for the lock meanwhile."""
    from handpipe.pipeline import snapshot

    mine = snapshot._PINS.pop(snapshot._key(ds), None)
    runner.run_stage("ingest.glove", ds, {"other": len(snapshot.read_manifest(ds)["runs"])}, [src], lambda: {"glove": df})
    snapshot.release_pin(ds)
    if mine is not None:
        snapshot._PINS[snapshot._key(ds)] = mine


def test_a_writer_that_waited_for_the_lock_works_on_the_snapshot_current_then(tmp_path, make_glove, run_cli, monkeypatch):
    """fit synergies resolves and reads its table before run_stage; when another writer commits while it waits for the
    lock, the fit must be of the new table (skip check included), not of the one it saw before the wait."""
    from contextlib import contextmanager

    from handpipe.pipeline import snapshot

    src = tmp_path / "in.txt"
    src.write_text("x")
    ds = tmp_path / "ds"
    runner.run_stage("ingest.glove", ds, {}, [src], lambda: {"glove": make_glove(n_subjects=2, seed=0)})
    snapshot.release_all_pins()
    code, _, err = run_cli("-q", "fit", "synergies", "--in", str(ds), "--table", "glove")
    assert code == 0, err
    real, raced = snapshot.writer_lock, []

    @contextmanager
    def racing_lock(dataset, *a, **k):
        if not raced and not snapshot.holds_lock(dataset):   # the command's first wait for the lock
            raced.append(1)
            _other_writer_commits(dataset, src, make_glove(n_subjects=2, seed=1))
        with real(dataset, *a, **k):
            yield

    monkeypatch.setattr(snapshot, "writer_lock", racing_lock)
    code, _, err = run_cli("fit", "synergies", "--in", str(ds), "--table", "glove")
    assert code == 0, err
    assert raced and "skipped" not in err, err
    m = json.loads((ds / "manifest.json").read_text())
    run = m["runs"][-1]
    assert run["stage"] == "fit.synergies" and m["snapshot"] == 4
    assert run["input_snapshot"] == 3, "the fit pairs with the glove table current when it got the lock"
    assert run["input_tables"]["glove"] == m["entries"]["glove"]["sha256"]


def test_run_stage_refuses_reads_of_a_snapshot_replaced_while_waiting(tmp_path, make_glove):
    """A caller that read the dataset before run_stage took the lock, and another writer committed meanwhile: one
    line, nothing written (its reads would not be of the snapshot it commits on top of)."""
    from handpipe.pipeline import snapshot
    from handpipe.pipeline.errors import HandpipeError

    src = tmp_path / "in.txt"
    src.write_text("x")
    ds = tmp_path / "ds"
    runner.run_stage("ingest.glove", ds, {}, [src], lambda: {"glove": make_glove(n_subjects=1, seed=0)})
    snapshot.release_all_pins()
    calls = []
    with snapshot.session():
        df = io.read_table(ds / "glove")   # pins snapshot 1
        _other_writer_commits(ds, src, make_glove(n_subjects=1, seed=1))
        with pytest.raises(HandpipeError, match=r"read \(1\).*found snapshot 2.*nothing was written"):
            runner.run_stage("fit.sync", ds, {}, [], lambda: calls.append(df) or {}, input_tables=["glove"])
    assert not calls and snapshot.current_id(ds) == 2


def test_skip_check_reruns_when_committed_outputs_are_damaged(_glove_df, tmp_path):
    """Unchanged inputs and parameters skip the run only while the files its outputs' manifest entries list exist with
    the sizes the commit recorded: a deleted or truncated part re-runs the stage (saying why), which repairs it."""
    from handpipe.pipeline import snapshot

    src = tmp_path / "in.txt"
    src.write_text("x")
    calls, said = [], []

    def compute(ctx):
        calls.append(1)
        for i, subject in enumerate(("S01", "S02")):
            io.write_part(ctx.part_path("glove", i, {"subject": subject}), _glove_df(subject=subject), "glove")
        return runner.StageOutput(tables={"glove_quarantine": pd.DataFrame({"source": [], "line": [], "reason": [], "content": []})},
                                  staged={"glove": ctx.table_root("glove")})

    ds = tmp_path / "ds"
    runner.run_stage("ingest.glove", ds, {}, [src], compute)
    assert runner.run_stage("ingest.glove", ds, {}, [src], compute).skipped and len(calls) == 1

    def part(i):
        e = snapshot.read_manifest(ds)["entries"]["glove"]
        assert set(e["sizes"]) == set(e["files"])
        return snapshot.meta_dir(ds) / "objects" / e["object"] / "glove" / sorted(e["files"])[i]

    part(1).unlink()
    r = runner.run_stage("ingest.glove", ds, {}, [src], compute, log=said.append)
    assert not r.skipped and len(calls) == 2 and len(io.read_table(ds / "glove")) == 20
    assert "not intact (" + str(ds / "glove" / "subject=S02") in said[0] and "is missing); running it again" in said[0], said
    with open(part(0), "r+b") as f:
        f.truncate(100)
    said.clear()
    r = runner.run_stage("ingest.glove", ds, {}, [src], compute, log=said.append)
    assert not r.skipped and len(calls) == 3 and "has 100 bytes, its run wrote" in said[0], said
    assert runner.run_stage("ingest.glove", ds, {}, [src], compute).skipped and len(calls) == 3
