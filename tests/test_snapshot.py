"""Snapshot commits: one atomic switch per run, staged part files (INTERFACES B), pins, leftovers, legacy import."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from handpipe.pipeline import io, runner, snapshot
from handpipe.pipeline.errors import HandpipeError
from handpipe.schemas import HUMAN24_JOINTS, SchemaError


def glove_df(n=6, subject="S01", session="1", trial="t1", seed=0):
    rng = np.random.default_rng(seed)
    d = {"subject": [subject] * n, "session": [session] * n, "trial": [trial] * n, "frame": np.arange(n),
         "t": np.arange(n) / 100.0, "grasp": [None] * n, "object": [None] * n, "phase": ["rest"] * n}
    for j in HUMAN24_JOINTS + ("wrist_fe", "wrist_aa"):
        d[j] = rng.normal(size=n)
    d["estimated"] = [""] * n
    return pd.DataFrame(d)


def quarantine_df(sources=()):
    return pd.DataFrame({"source": list(sources), "line": list(range(1, len(sources) + 1)),
                         "reason": ["bad"] * len(sources), "content": ["x"] * len(sources)})


@pytest.fixture()
def src(tmp_path):
    p = tmp_path / "in.txt"
    p.write_text("x")
    return p


def test_run_is_one_snapshot_with_stable_links(tmp_path, src):
    ds = tmp_path / "ds"
    r = runner.run_stage("ingest.glove", ds, {}, [src], lambda: {"glove": glove_df(), "glove_quarantine": quarantine_df(["a"])})
    assert r.snapshot == 1 and snapshot.current_id(ds) == 1
    for rel in ("glove", "quarantine/glove.parquet", "manifest.json"):
        assert os.path.islink(ds / rel) and os.readlink(ds / rel).startswith(("../.handpipe/current", ".handpipe/current"))
    assert len(pd.read_parquet(ds / "glove")) == 6   # plain pandas through the link
    m = json.loads((ds / "manifest.json").read_text())
    assert m["snapshot"] == 1 and m["entries"]["glove"]["rows"] == 6
    assert m["entries"]["glove"]["sha256"] == io.table_fingerprint(ds / "glove")
    runner.run_stage("ingest.glove", ds, {"a": 2}, [src], lambda: {"glove": glove_df(3)})
    assert snapshot.current_id(ds) == 2
    m = json.loads((ds / "manifest.json").read_text())
    # the quarantine table of run 1 is kept (this run did not write it); glove is the new version
    assert m["entries"]["quarantine/glove.parquet"]["object"] != m["entries"]["glove"]["object"]
    assert len(io.read_table(ds / "glove")) == 3 and len(io.read_table(ds / "quarantine" / "glove.parquet")) == 1
    assert [r["stage"] for r in m["runs"]] == ["ingest.glove", "ingest.glove"]
    assert snapshot.leftovers(ds) == []


def _fake_partition_stage(ctx: runner.StageContext) -> runner.StageOutput:
    """A stage whose partition tasks write their own part files (INTERFACES B)."""
    for i, (subject, session) in enumerate([("S01", "1"), ("S01", "2"), ("S02", "1")]):
        df = glove_df(4 + i, subject, session, trial=f"t{i}", seed=i)
        path = ctx.part_path("glove", i, {"subject": subject, "session": session})
        assert path.is_relative_to(ctx.staging) and path.name == f"part-{i:05d}.parquet"
        io.write_part(path, df, "glove")
        io.write_part(path, df, "glove")   # a retried task overwrites its part: idempotent
    return runner.StageOutput(staged={"glove": ctx.staging / "glove"}, tables={"glove_quarantine": quarantine_df()})


def test_staged_parts_are_committed_like_tables(tmp_path, src):
    ds = tmp_path / "ds"
    seen = []

    def compute(ctx):
        seen.append(ctx.staging)
        assert ctx.staging.is_dir() and ctx.staging.is_relative_to(ds)
        return _fake_partition_stage(ctx)

    r = runner.run_stage("ingest.glove", ds, {}, [src], compute)
    assert r.rows["glove"] == 4 + 5 + 6 and not seen[0].exists()
    back = io.read_table(ds / "glove")
    assert len(back) == 15 and sorted(back["session"].unique()) == ["1", "2"]
    assert (ds / "glove" / "subject=S01" / "session=2" / "part-00001.parquet").is_file()
    # the footer carries the schema exactly as write_table writes it
    assert io.table_metadata(ds / "glove")["schema"]["name"] == "glove"
    m = json.loads((ds / "manifest.json").read_text())
    assert m["runs"][-1]["outputs"]["glove"]["rows"] == 15


def test_staged_parts_with_a_foreign_schema_are_refused(tmp_path, src):
    ds = tmp_path / "ds"
    runner.run_stage("ingest.glove", ds, {}, [src], lambda: {"glove": glove_df(2)})

    def compute(ctx):
        p = ctx.part_path("glove", 0, {"subject": "S01", "session": "1"})
        io.write_part(p, quarantine_df(["a"]), "quarantine")
        return runner.StageOutput(staged={"glove": ctx.staging / "glove"})

    with pytest.raises(SchemaError, match="expected a part of table 'glove'"):
        runner.run_stage("ingest.glove", ds, {"x": 1}, [src], compute)
    assert snapshot.current_id(ds) == 1 and len(io.read_table(ds / "glove")) == 2
    assert snapshot.leftovers(ds) == []


def test_failed_first_run_leaves_no_dataset(tmp_path, src):
    ds = tmp_path / "new"

    def boom():
        raise RuntimeError("stage failed")

    with pytest.raises(RuntimeError):
        runner.run_stage("ingest.glove", ds, {}, [src], boom)
    assert not ds.exists()


def test_incremental_replace_keeps_other_partitions(tmp_path, src):
    ds = tmp_path / "ds"
    rep = lambda keys: runner.Replace(("subject", "session", "trial"), set(keys), "recording")  # noqa: E731

    def run(dfs, keys, sources):
        def compute():
            return runner.StageOutput(tables={"glove": pd.concat(dfs, ignore_index=True), "glove_quarantine": quarantine_df(sources)},
                                      replace={"glove": rep(keys), "glove_quarantine": runner.Replace(("source",), {(s,) for s in sources})})
        return runner.run_stage("ingest.glove", ds, {"k": sorted(keys)}, [src], compute)

    a = glove_df(5, "S01", "1", "a")
    b = glove_df(7, "S01", "1", "b", seed=1)
    r1 = run([a], [("S01", "1", "a")], ["a.txt"])
    assert r1.merged == {}   # nothing to merge into
    r2 = run([b], [("S01", "1", "b")], ["b.txt"])
    assert r2.merged["glove"] == {"added": 1, "replaced": 0, "kept": 1, "unit": "recording"}
    g = io.read_table(ds / "glove")
    assert sorted(g["trial"].unique()) == ["a", "b"] and len(g) == 12
    assert sorted(io.read_table(ds / "quarantine" / "glove.parquet")["source"]) == ["a.txt", "b.txt"]
    # the same recording again replaces only its own rows; an untouched part file is hard-linked, not copied
    a2 = glove_df(3, "S01", "1", "a", seed=5)
    c = glove_df(2, "S02", "1", "c", seed=6)
    r3 = run([a2, c], [("S01", "1", "a"), ("S02", "1", "c")], ["a.txt"])
    assert r3.merged["glove"] == {"added": 1, "replaced": 1, "kept": 1, "unit": "recording"}
    g = io.read_table(ds / "glove")
    assert g.groupby("trial").size().to_dict() == {"a": 3, "b": 7, "c": 2}
    assert np.allclose(g[g.trial == "a"]["index_pip"].to_numpy(), a2["index_pip"].to_numpy())
    assert r3.rows["glove"] == 12 and snapshot.leftovers(ds) == []
    m = json.loads((ds / "manifest.json").read_text())
    assert m["entries"]["glove"]["sha256"] == io.table_fingerprint(ds / "glove")


def test_incremental_keeps_untouched_files_as_hard_links(tmp_path, src):
    ds = tmp_path / "ds"

    def run(df, keys):
        return runner.run_stage("ingest.glove", ds, {"k": sorted(keys)}, [src], lambda: runner.StageOutput(
            tables={"glove": df}, replace={"glove": runner.Replace(("subject", "session", "trial"), set(keys))}))

    run(glove_df(4, "S01", "1", "a"), [("S01", "1", "a")])
    f1 = next((ds / "glove" / "subject=S01").rglob("*.parquet")).resolve()
    run(glove_df(4, "S02", "1", "b"), [("S02", "1", "b")])
    f2 = next((ds / "glove" / "subject=S01").rglob("*.parquet")).resolve()
    assert f1 != f2 and os.stat(f2).st_ino == os.stat(f1).st_ino or not f1.exists()


def test_reader_keeps_its_snapshot_while_a_writer_commits(tmp_path, src):
    ds = tmp_path / "ds"
    runner.run_stage("ingest.glove", ds, {}, [src], lambda: {"glove": glove_df(4)})
    snapshot.release_all_pins()
    p = snapshot.pin(ds)
    assert p.snapshot == 1
    pinned = io.pinned_path(ds / "glove")
    h1 = io.table_fingerprint(ds / "glove")
    # other "processes" commit twice (the pin of this process is taken out of the way and put back)
    mine = snapshot._PINS.pop(snapshot._key(ds))
    for k in range(2):
        runner.run_stage("ingest.glove", ds, {"k": k}, [src], lambda: {"glove": glove_df(9)})
        snapshot.release_all_pins()
    snapshot._PINS[snapshot._key(ds)] = mine
    assert snapshot.current_id(ds) == 3
    assert pinned.exists(), "the pinned snapshot's table survives later commits' clean-up"
    assert len(io.read_table(ds / "glove")) == 4 and io.table_fingerprint(ds / "glove") == h1
    snapshot.release_all_pins()
    assert len(io.read_table(ds / "glove")) == 9
    # once nobody reads it, the next writer removes it
    runner.run_stage("ingest.glove", ds, {"k": 9}, [src], lambda: {"glove": glove_df(2)})
    assert not pinned.exists()


def test_leftovers_are_listed_and_repaired(tmp_path, src):
    ds = tmp_path / "ds"
    runner.run_stage("ingest.glove", ds, {}, [src], lambda: {"glove": glove_df(4)})
    md = snapshot.meta_dir(ds)
    (md / "staging" / "dead-run" / "glove").mkdir(parents=True)
    (md / "objects" / "orphan" / "glove").mkdir(parents=True)
    (md / "snapshots" / "00000009").mkdir()
    os.symlink(".handpipe/current/glove_sensors", ds / "glove_sensors")   # link of a never-committed table
    (ds / "glove").unlink()                                                # a link lost in a kill
    (ds / ".manifest.json.tmp-abc").write_text("{")                       # older handpipe's temp file
    why = {p.relative_to(ds).as_posix(): w for p, w in snapshot.leftovers(ds)}
    assert set(why) == {".handpipe/staging/dead-run", ".handpipe/objects/orphan", ".handpipe/snapshots/00000009",
                        "glove_sensors", "glove", ".manifest.json.tmp-abc"}
    snapshot.recover(ds)
    assert snapshot.leftovers(ds) == [] and len(io.read_table(ds / "glove")) == 4
    assert not os.path.lexists(ds / "glove_sensors")


def test_legacy_dataset_is_imported_as_snapshot_1(tmp_path, src):
    ds = tmp_path / "ds"
    io.write_table(ds / "glove", glove_df(5), "glove")
    (ds / "manifest.json").write_text(json.dumps({"handpipe_manifest": 1, "runs": [
        {"stage": "ingest.glove", "key": None, "fingerprint": "x", "finished": "then",
         "outputs": {"glove": {"path": "glove", "rows": 5}}}]}))
    (ds / ".handpipe-tmp" / "abc").mkdir(parents=True)
    runner.run_stage("ingest.glove", ds, {}, [src], lambda: {"glove_quarantine": quarantine_df(["z"])})
    assert snapshot.current_id(ds) == 2 and os.path.islink(ds / "glove")
    assert len(io.read_table(ds / "glove")) == 5
    m = json.loads((ds / "manifest.json").read_text())
    assert [r["stage"] for r in m["runs"]] == ["ingest.glove", "ingest.glove"]
    assert not (ds / ".handpipe-tmp").exists() and snapshot.leftovers(ds) == []


def test_row_counts_come_from_footers(tmp_path):
    io.write_table(tmp_path / "glove", pd.concat([glove_df(3), glove_df(4, "S02")]), "glove")
    assert io.count_rows(tmp_path / "glove") == 7
    assert sum(pq.ParquetFile(f).metadata.num_rows for f in io.data_files(tmp_path / "glove")) == 7


def _glove_recording_dirs(tmp_path, repo) -> dict:
    """One folder per subject (su01, su03), each with one GraspDB recording and its sidecar."""
    import shutil

    src = repo / "sample_data" / "glove" / "graspdb"
    dirs = {}
    for su in ("su01", "su03"):
        d = tmp_path / su
        d.mkdir()
        for f in src.glob(f"01_ex01-rad-001-grasp-{su}*"):
            shutil.copy(f, d / f.name)
        dirs[su] = d
    return dirs


def test_ingest_glove_adds_recordings_and_replace_replaces(tmp_path, repo, run_cli):

    dirs = _glove_recording_dirs(tmp_path, repo)
    ds = tmp_path / "ds"
    assert run_cli("ingest", "glove", str(dirs["su01"]), "--out", str(ds))[0] == 0
    code, out, err = run_cli("ingest", "glove", str(dirs["su03"]), "--out", str(ds))
    assert code == 0 and "glove: added 1, replaced 0, kept 1 recording(s)" in " ".join(out.split())
    assert sorted(io.read_table(ds / "glove")["subject"].unique()) == ["su01", "su03"]
    n_glove, n_quarantine = len(io.read_table(ds / "glove")), len(io.read_table(ds / "quarantine" / "glove.parquet"))
    code, out, err = run_cli("ingest", "glove", str(dirs["su01"]), "--out", str(ds), "--force")
    assert "added 0, replaced 1, kept 1" in " ".join(out.split())
    # the same recording again: nothing doubled, in the tables or in the quarantine
    assert len(io.read_table(ds / "glove")) == n_glove
    assert len(io.read_table(ds / "quarantine" / "glove.parquet")) == n_quarantine
    assert run_cli("ingest", "glove", str(dirs["su03"]), "--out", str(ds), "--replace")[0] == 0
    assert sorted(io.read_table(ds / "glove")["subject"].unique()) == ["su03"]


def test_incremental_ingest_metadata_describes_the_whole_table(tmp_path, repo, run_cli):
    """Two ingests into one dataset, then a third replacing one recording: table_metadata and _common_metadata
    of glove/ and glove_sensors/ list exactly the recordings in the table, each with the facts of the run that wrote it."""
    import shutil

    dirs = _glove_recording_dirs(tmp_path, repo)
    ds = tmp_path / "ds"

    def meta(table):
        extra = io.table_metadata(ds / table)["extra"]
        common = json.loads(pq.read_schema(ds / table / io.COMMON_METADATA).metadata[b"handpipe.extra"])
        assert common == extra
        trials = sorted(io.read_table(ds / table)["trial"].unique())
        assert [r["trial"] for r in extra["recordings"]] == trials, (table, extra["recordings"], trials)
        return extra, trials

    for su in ("su01", "su03"):
        assert run_cli("-q", "ingest", "glove", str(dirs[su]), "--out", str(ds))[0] == 0
    g, trials = meta("glove")
    s, _ = meta("glove_sensors")
    assert len(trials) == 2 and sorted(g["estimated"]) == trials and g["glove_layouts"] == s["glove_layouts"] == ["cyberglove22"]
    default_mapping = g["mapping"]
    assert isinstance(default_mapping, str)
    # the third ingest replaces su01's recording, read through another mapping file
    other = tmp_path / "mapping.json"
    shutil.copy(repo / "schemas" / "gloves" / "mapping_human24_default.json", other)
    code, out, err = run_cli("ingest", "glove", str(dirs["su01"]), "--out", str(ds), "--mapping", str(other))
    assert code == 0 and "added 0, replaced 1, kept 1" in " ".join(out.split()), out + err
    g, trials2 = meta("glove")
    assert trials2 == trials and sorted(g["estimated"]) == trials
    by_trial = {r["trial"]: r["mapping"] for r in g["recordings"]}
    su01 = next(t for t in trials if "su01" in t)
    assert by_trial[su01] == str(other.resolve()) and set(by_trial.values()) == {str(other.resolve()), default_mapping}
    assert g["mapping"] == sorted([default_mapping, str(other.resolve())])   # a table of two mappings says so
    s, _ = meta("glove_sensors")
    assert len(s["recordings"]) == 2 and s["glove_layouts"] == ["cyberglove22"]
    # --replace: the metadata is the one run's again
    assert run_cli("-q", "ingest", "glove", str(dirs["su03"]), "--out", str(ds), "--replace")[0] == 0
    g, trials3 = meta("glove")
    assert len(trials3) == 1 and "su03" in trials3[0] and g["mapping"] == default_mapping and list(g["estimated"]) == trials3


def test_quarantine_is_keyed_by_the_resolved_path_however_it_is_typed(tmp_path, repo, run_cli, monkeypatch):
    """A recording ingested as rec/ and then as /abs/rec/ is one source: its quarantined rows are replaced, not doubled."""
    src = repo / "sample_data" / "glove" / "graspdb" / "01_ex01-rad-001-grasp-su01.txt"
    (tmp_path / "rec").mkdir()
    lines = src.read_text().splitlines(keepends=True)
    (tmp_path / "rec" / src.name).write_text("".join(lines[:10] + ["garbage 1 2 x\n"] + lines[10:]))
    monkeypatch.chdir(tmp_path)
    want = str((tmp_path / "rec" / src.name).resolve())

    def quarantine():
        return io.read_table(tmp_path / "ds" / "quarantine" / "glove.parquet")

    assert run_cli("-q", "ingest", "glove", "rec", "--out", "ds")[0] == 0
    q1 = quarantine()
    assert len(q1) >= 1 and set(q1["source"]) == {want}
    # skip-if-unchanged agrees (fingerprints of resolved paths), and a forced re-run replaces the same rows
    code, out, err = run_cli("ingest", "glove", str(tmp_path / "rec"), "--out", "ds")
    assert code == 0 and "unchanged" in " ".join((out + err).split()), out + err
    assert run_cli("-q", "ingest", "glove", str(tmp_path / "rec"), "--out", str(tmp_path / "ds"), "--force")[0] == 0
    assert quarantine().equals(q1)
    (tmp_path / "link").symlink_to(tmp_path / "rec")
    assert run_cli("-q", "ingest", "glove", "link", "--out", "ds", "--force")[0] == 0
    assert quarantine().equals(q1)


def test_clicks_quarantine_names_the_resolved_path(tmp_path, monkeypatch):
    from handpipe.pipeline.cmd_rgbd import _parse_clicks

    (tmp_path / "clicks.csv").write_text("frame,label,u,v\n0,nosuchlabel,1,2\n")
    monkeypatch.chdir(tmp_path)
    _, bad = _parse_clicks(Path("clicks.csv"), {"thumb": 0})
    assert [b[0] for b in bad] == [str((tmp_path / "clicks.csv").resolve())]


def test_merge_extra_rule():
    old = {"recordings": [{"trial": "a", "x": 1}, {"trial": "b", "x": 2}], "note": "old"}
    new = {"recordings": [{"trial": "b", "x": 3}, {"trial": "c", "x": 4}], "note": "new"}
    m = io.merge_extra(old, new, {"a", "b", "c"}, lambda recs: {"xs": [r["x"] for r in recs]})
    assert m == {"recordings": [{"trial": "a", "x": 1}, {"trial": "b", "x": 3}, {"trial": "c", "x": 4}], "note": "new", "xs": [1, 3, 4]}
    # an old recording no longer in the table is dropped; without per-recording records the new run's fields stand
    assert [r["trial"] for r in io.merge_extra(old, new, {"b", "c"})["recordings"]] == ["b", "c"]
    assert io.merge_extra({"k": 1}, {"k": 2}, {"a"}) == {"k": 2}
    assert io.merge_extra(old, new, None)["recordings"] == new["recordings"]


def test_parts_of_runs_with_different_columns_read_as_their_union(tmp_path, src):
    """An 18-sensor recording added to a 22-sensor dataset: no column of either is dropped on read."""
    ds = tmp_path / "ds"
    ids = ["subject", "session", "trial", "frame", "t", "grasp", "object", "phase"]

    def run(df, keys):
        return runner.run_stage("ingest.glove", ds, {"k": sorted(keys)}, [src], lambda: runner.StageOutput(
            tables={"glove_sensors": df}, replace={"glove_sensors": runner.Replace(("subject", "session", "trial"), set(keys))}))

    run(glove_df(3, "S01", "1", "a")[ids].assign(s1=1.0), [("S01", "1", "a")])
    run(glove_df(4, "S02", "1", "b")[ids].assign(s1=2.0, s2=3.0), [("S02", "1", "b")])
    t = io.read_table(ds / "glove_sensors")
    assert len(t) == 7 and t["s2"].isna().sum() == 3 and (t.loc[t.subject == "S02", "s2"] == 3.0).all()


def test_library_reads_follow_current_outside_a_session(tmp_path, src):
    """Pins live for a command (a session); a notebook reading with io.read_table sees each new commit."""
    ds = tmp_path / "ds"
    snapshot.release_all_pins()
    runner.run_stage("ingest.glove", ds, {}, [src], lambda: {"glove": glove_df(4)})
    assert len(io.read_table(ds / "glove")) == 4 and not snapshot._PINS
    runner.run_stage("ingest.glove", ds, {"a": 1}, [src], lambda: {"glove": glove_df(9)})
    assert len(io.read_table(ds / "glove")) == 9 and not snapshot._PINS
    with snapshot.session():
        assert len(io.read_table(ds / "glove")) == 9 and snapshot._PINS
    assert not snapshot._PINS


# ---------------------------------------------------------------------------------------------- damaged snapshots
def _three_snapshots(ds, src):
    """Snapshot 1: glove + quarantine; 2: a new glove; 3: a new quarantine (snapshots 2 and 3 are kept)."""
    runner.run_stage("ingest.glove", ds, {}, [src], lambda: {"glove": glove_df(4), "glove_quarantine": quarantine_df(["a"])})
    runner.run_stage("ingest.glove", ds, {"k": 2}, [src], lambda: {"glove": glove_df(5)})
    runner.run_stage("ingest.glove", ds, {"k": 3}, [src], lambda: {"glove_quarantine": quarantine_df(["a", "b"])})
    snapshot.release_all_pins()
    assert snapshot.current_id(ds) == 3 and sorted(os.listdir(snapshot.meta_dir(ds) / 'snapshots')) == ['00000002', '00000003']
    return json.loads((snapshot.snapshot_dir(ds, 3) / "manifest.json").read_text())


def _objects(ds):
    return sorted(p.name for p in (snapshot.meta_dir(ds) / "objects").iterdir())


@pytest.mark.parametrize("how", ["deleted", "truncated"])
def test_current_snapshot_without_a_readable_manifest_is_damaged_not_empty(tmp_path, src, run_cli, how):
    ds = tmp_path / "ds"
    m3 = _three_snapshots(ds, src)
    q3 = m3["entries"]["quarantine/glove.parquet"]["object"]
    objects = _objects(ds)
    mf = snapshot.snapshot_dir(ds, 3) / "manifest.json"
    if how == "deleted":
        mf.unlink()
    else:
        mf.write_text(mf.read_text()[:200])
    # nothing the damaged snapshot links is a leftover: no table link, no object
    assert snapshot.leftovers(ds) == []
    code, out, err = run_cli("dataset", "check", str(ds))
    assert code == 1 and "leftover" not in out and str(mf) in out + err, (out, err)
    assert "make snapshot 2 current" in err and "quarantine/glove.parquet" in err and "--repair" in err
    # readers and writers stop naming the manifest (not "the dataset changed 100 times"); nothing is touched
    with snapshot.session(), pytest.raises(HandpipeError, match="manifest"):
        io.read_table(ds / "glove")
    with pytest.raises(HandpipeError, match="nothing was written"):
        runner.run_stage("ingest.glove", ds, {"k": 4}, [src], lambda: {"glove": glove_df(2)})
    assert _objects(ds) == objects and os.path.islink(ds / "glove")
    code, out, err = run_cli("report", "card", "--in", str(ds))
    assert code == 1 and "manifest" in err
    # --repair makes the newest intact snapshot current, says what rolls back, keeps the damaged snapshot's data
    code, out, err = run_cli("dataset", "check", str(ds), "--repair")
    assert code == 0 and out.strip().endswith("ok"), (out, err)
    assert "made snapshot 2 current" in err and "quarantine/glove.parquet" in err
    assert snapshot.current_id(ds) == 2 and _objects(ds) == objects
    aside = snapshot.meta_dir(ds) / "damaged" / "00000003"
    assert os.path.realpath(aside / "quarantine" / "glove.parquet").startswith(str(snapshot.meta_dir(ds) / "objects" / q3))
    assert len(io.read_table(ds / "quarantine" / "glove.parquet")) == 1 and len(io.read_table(ds / "glove")) == 5
    # the next commit is snapshot 3 again; its clean-up keeps what the set-aside snapshot links
    runner.run_stage("ingest.glove", ds, {"k": 5}, [src], lambda: {"glove": glove_df(3)})
    snapshot.release_all_pins()
    assert snapshot.current_id(ds) == 3 and (snapshot.meta_dir(ds) / "objects" / q3).is_dir()
    assert snapshot.leftovers(ds) == []


def test_damaged_current_without_an_intact_snapshot_is_refused(tmp_path, src, run_cli):
    ds = tmp_path / "ds"
    runner.run_stage("ingest.glove", ds, {}, [src], lambda: {"glove": glove_df(4)})
    snapshot.release_all_pins()
    (snapshot.snapshot_dir(ds, 1) / "manifest.json").unlink()
    objects = _objects(ds)
    code, out, err = run_cli("dataset", "check", str(ds), "--repair")
    assert code == 1 and "cannot be repaired automatically" in err and "copy of the dataset" in err, err
    assert _objects(ds) == objects and snapshot.current_id(ds) == 1


def test_lost_current_link_is_reported_and_repaired(tmp_path, src, run_cli):
    ds = tmp_path / "ds"
    _three_snapshots(ds, src)
    (snapshot.meta_dir(ds) / "current").unlink()
    objects = _objects(ds)
    code, out, err = run_cli("dataset", "check", str(ds))
    assert code == 1 and "current" in err and "found nothing" in err and "snapshot 3" in err, (out, err)
    code, out, err = run_cli("report", "card", "--in", str(ds))
    assert code == 1 and ".handpipe/current" in err   # not every table "missing"
    with pytest.raises(HandpipeError):
        runner.run_stage("ingest.glove", ds, {"k": 4}, [src], lambda: {"glove": glove_df(2)})
    assert _objects(ds) == objects
    code, out, err = run_cli("dataset", "check", str(ds), "--repair")
    assert code == 0 and out.strip().endswith("ok") and "snapshot 3" in err, (out, err)
    assert snapshot.current_id(ds) == 3 and len(io.read_table(ds / "quarantine" / "glove.parquet")) == 2


def test_first_commit_killed_before_the_switch_is_a_leftover_not_damage(tmp_path, src):
    ds = tmp_path / "ds"
    runner.run_stage("ingest.glove", ds, {}, [src], lambda: {"glove": glove_df(4)})
    snapshot.release_all_pins()
    # as a kill at commit point 4/5 of the first commit leaves it: the snapshot, its marker, no current link
    (snapshot.meta_dir(ds) / "current").unlink()
    (snapshot.meta_dir(ds) / "first-commit").touch()
    runner.run_stage("ingest.glove", ds, {}, [src], lambda: {"glove": glove_df(2)})
    assert snapshot.current_id(ds) == 1 and snapshot.leftovers(ds) == []
    assert not (snapshot.meta_dir(ds) / "first-commit").exists()


def test_snapshot_link_to_another_table_version_is_caught_and_repointed(tmp_path, src, run_cli):
    ds = tmp_path / "ds"
    m3 = _three_snapshots(ds, src)
    link = snapshot.snapshot_dir(ds, 3) / "glove"
    right = os.readlink(link)
    other = m3["entries"]["quarantine/glove.parquet"]["object"]
    os.unlink(link)
    os.symlink(f"../../objects/{other}/quarantine", link)   # another run's object
    code, out, err = run_cli("dataset", "check", str(ds))     # the plain check reads the links (cheap)
    assert code == 1 and str(link) in out and "--repair" in err, (out, err)
    with snapshot.session(), pytest.raises(HandpipeError, match="expected snapshot 3's link"):
        io.read_table(ds / "glove")
    code, out, err = run_cli("dataset", "check", str(ds), "--repair")
    assert code == 0 and "re-pointed" in err, (out, err)
    assert os.readlink(link) == right and len(io.read_table(ds / "glove")) == 5
    assert run_cli("dataset", "check", str(ds), "--deep")[0] == 0


def test_damaged_table_messages_name_the_file_and_the_fix(tmp_path, src, run_cli):
    ds = tmp_path / "ds"
    runner.run_stage("ingest.glove", ds, {}, [src], _fake_partition_stage)
    snapshot.release_all_pins()
    obj = Path(os.path.realpath(ds / "glove"))
    part = obj / "subject=S01" / "session=2" / "part-00001.parquet"
    data = part.read_bytes()
    part.unlink()
    for args in ((), ("--repair",)):
        code, out, err = run_cli("dataset", "check", str(ds), *args)
        assert code == 1 and "subject=S01/session=2/part-00001.parquet" in out, (out, err)
        assert "--force" in err, err
    # a truncated part: footer and hash problems of one table count as one damaged table
    part.write_bytes(data[: len(data) // 2])
    code, out, err = run_cli("dataset", "check", str(ds), "--deep")
    assert code == 1 and out.count("damaged:") == 2 and "1 committed table(s) damaged" in err, (out, err)
    code, out, err = run_cli("report", "card", "--in", str(ds), "--json")
    rows = json.loads(out)["tables"]["glove"]
    assert rows.startswith("unreadable: truncated or corrupt Parquet file") and "dataset check" in rows and "Arrow" not in rows
