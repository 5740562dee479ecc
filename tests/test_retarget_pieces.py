"""fit retarget piece by piece (pipeline/retarget_pieces.py): the same table as one solve of the whole table.

The pieces are made small here (PIECE_ROWS = 512, CHUNK-aligned) so that a 1,100-frame recording is cut into
three pieces that continue from each other: warm starts, the step regulariser, the low-pass and DexPilot's
projection state cross the cuts.  Paths whose maths is per frame (joint-map, position without the step
regulariser, the low-pass) must match bitwise; the coupled step-regularised solve within its tolerance (its
Levenberg-Marquardt iterations stop when the whole batch has converged, and the batch is a piece here, all
the trials of a subject in the whole-table solve)."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from handpipe.pipeline import io
from handpipe.pipeline import retarget_pieces as pieces
from handpipe.stages import retarget_config as rt_config
from handpipe.stages.handmodel import load_hand
from handpipe.stages.ik import continuation_anchors, solve_sequence, solve_tasks
from handpipe.stages.retarget_table import retarget_table


@pytest.fixture
def small_pieces(monkeypatch):
    monkeypatch.setattr(pieces, "PIECE_ROWS", 512)


def _glove(make_glove, glove_rows, long_frames=1100, seed=3):
    """Short trials of 2 subjects and one long recording of smooth motion (cut into pieces)."""
    df = make_glove(n_subjects=2, trials_per_grasp=1, frames=50, seed=seed)
    h = load_hand("human24")
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(h.lower, float), np.asarray(h.upper, float)
    t = np.linspace(0, 6 * np.pi, long_frames)[:, None]
    q = (lo + hi) / 2 + 0.35 * (hi - lo) * np.sin(t * rng.uniform(0.3, 1.0, 24) + rng.uniform(0, 6, 24))
    long = glove_rows(q, subject="S02", trial="zz-long", rate=100.0, grasp="circular_power", object="obj", phase="hold")
    return pd.concat([df, long], ignore_index=True)


MAX_ITER = 30   # the solves stop sooner: the same comparisons, in a fraction of the time (glove → DEXMART is unreachable)


def _whole(ds, robot, *, method="dls", objective="position", smooth=True, lowpass=None):
    """What the stage gives for the whole glove table at once (the command's settings for these options)."""
    hand = rt_config.with_config_tips(load_hand(robot))
    cfg = rt_config.load_config(hand, None)
    return retarget_table(hand, glove_df=io.read_table(ds / "glove"), source=str(ds / "glove"), lengths={}, scale=True,
                          method=method, mapping=None, reference=load_hand("human24"), align_fingers=False, tol=1e-3,
                          max_iter=MAX_ITER, restarts=12, objective=objective, config=cfg, smooth=smooth,
                          lowpass_alpha=lowpass)


def _cli(run_cli, ds, robot, *extra):
    code, out, err = run_cli("fit", "retarget", "--in", str(ds), "--robot", robot, "--force", "--max-iter", str(MAX_ITER),
                             *extra)
    assert code == 0, err
    df = io.read_table(ds / "retarget" / f"{robot}.parquet")
    return df, io.table_metadata(ds / "retarget" / f"{robot}.parquet")["extra"], out


def _as_table(df, path):
    """``df`` written as a retarget table and read back (the types the file gives)."""
    io.write_table(path, df, "retarget")
    return io.read_table(path)


def _summary(ds):
    from handpipe.pipeline import runner

    return runner.last_run(ds, "fit.retarget")["summary"]


def _strip(s):
    return {k: v for k, v in s.items() if k not in ("solve_s", "frames_per_s")}


@pytest.mark.parametrize("opts,kw", [
    (("--method", "joint-map"), {"method": "joint-map"}),
    (("--no-smooth",), {"smooth": False}),
    (("--no-smooth", "--lowpass", "0.4"), {"smooth": False, "lowpass": 0.4}),
], ids=["joint-map", "position-no-smooth", "lowpass"])
def test_pieces_equal_the_whole_table_bitwise(make_glove, glove_rows, run_cli, tmp_path, small_pieces, opts, kw):
    ds = tmp_path / "ds"
    io.write_table(ds / "glove", _glove(make_glove, glove_rows), "glove")
    plan = pieces.plan(ds / "glove", tips=False)
    recs = [r for t in plan["tasks"] for r in t["recs"]]
    assert max(r["n"] for r in recs) == 1100 and all(r["streamable"] for r in recs) and len(plan["tasks"]) < len(recs)
    df, meta, _ = _cli(run_cli, ds, "dexmart", *opts)
    whole, wmeta, wsum = _whole(ds, "dexmart", **kw)
    pd.testing.assert_frame_equal(df, _as_table(whole, tmp_path / "whole.parquet"), check_exact=True)
    assert json.loads(json.dumps(wmeta, default=str)) == meta
    assert _strip(_summary(ds)) == _strip(json.loads(json.dumps(wsum)))


@pytest.mark.parametrize("opts,kw", [
    ((), {}),
    (("--objective", "dexpilot"), {"objective": "dexpilot"}),
], ids=["position-smooth", "dexpilot"])
def test_pieces_equal_the_whole_table_within_tolerance(make_glove, glove_rows, run_cli, tmp_path, small_pieces, opts, kw):
    ds = tmp_path / "ds"
    io.write_table(ds / "glove", _glove(make_glove, glove_rows), "glove")
    df, meta, _ = _cli(run_cli, ds, "dexmart", *opts)
    whole, wmeta, wsum = _whole(ds, "dexmart", **kw)
    assert list(df.columns) == list(whole.columns) and len(df) == len(whole)
    for c in ("subject", "session", "trial", "frame", "sample", "grasp", "object"):
        assert df[c].tolist() == whole[c].tolist()
    joints = list(load_hand("dexmart").joint_names)
    np.testing.assert_allclose(df[joints].to_numpy(float), whole[joints].to_numpy(float), atol=1e-6, rtol=0)
    np.testing.assert_allclose(df["residual_m"], whole["residual_m"], atol=1e-7, rtol=0)
    np.testing.assert_allclose(df["objective_err_m"], whole["objective_err_m"], atol=1e-6, rtol=0)
    assert (df["reached"] == whole["reached"]).mean() > 0.999
    s = _summary(ds)
    assert s["frames"] == wsum["frames"] and abs(s["median_residual_mm"] - wsum["median_residual_mm"]) < 1e-3


def test_jobs_give_the_same_table(make_glove, glove_rows, run_cli, tmp_path, small_pieces):
    ds = tmp_path / "ds"
    io.write_table(ds / "glove", _glove(make_glove, glove_rows, long_frames=600), "glove")
    a, ma, _ = _cli(run_cli, ds, "dexmart", "--jobs", "1")
    ha = io.file_record(io.pinned_path(ds / "retarget" / "dexmart.parquet"))["sha256"]
    b, mb, _ = _cli(run_cli, ds, "dexmart", "--jobs", "2")
    hb = io.file_record(io.pinned_path(ds / "retarget" / "dexmart.parquet"))["sha256"]
    pd.testing.assert_frame_equal(a, b, check_exact=True)
    assert ma == mb and ha == hb
    keys = a[["subject", "session", "trial", "frame"]]
    assert keys.equals(keys.sort_values(list(keys.columns)).reset_index(drop=True)), "rows in table order"


def test_rows_stored_out_of_order_are_sorted_per_recording(make_glove, glove_rows, run_cli, tmp_path, small_pieces):
    ds = tmp_path / "ds"
    g = _glove(make_glove, glove_rows, long_frames=600)
    shuffled = g.sample(frac=1.0, random_state=1).reset_index(drop=True)
    io.write_table(ds / "glove", shuffled, "glove")
    plan = pieces.plan(ds / "glove", tips=False)
    assert not any(r["streamable"] for t in plan["tasks"] for r in t["recs"])
    df, _, _ = _cli(run_cli, ds, "dexmart", "--method", "joint-map")
    whole, _, _ = _whole(ds, "dexmart", method="joint-map")
    pd.testing.assert_frame_equal(df, _as_table(whole, tmp_path / "whole.parquet"), check_exact=True)


def test_fingertips_parquet_and_csv_give_the_same_table(run_cli, tmp_path, small_pieces, monkeypatch):
    """A fingertips table with open-hand rows (the finger lengths to scale to): streamed from Parquet (plan's
    open-hand rows and finger scan) and from CSV (converted in batches of 100 rows, then streamed) give the same
    table; the snapshot keeps neither the converted CSV nor the pieces."""
    monkeypatch.setattr(io, "CSV_BATCH_ROWS", 100)
    h = load_hand("human24")
    rng = np.random.default_rng(5)
    rows = []
    for s in ("A", "B"):
        n = 700 if s == "A" else 80
        q = h.random_q(1, 11)[0] + 0.2 * np.sin(np.linspace(0, 3, n))[:, None] * rng.uniform(0.2, 1, h.n_joints)
        q = np.clip(q, h.lower, h.upper)
        q[:5] = 0.0
        tips = h.fingertips(q)
        d = {"subject": s, "trial": "t1", "frame": np.arange(n), "sample": np.arange(n), "open_hand": np.arange(n) < 5}
        for j, f in enumerate(h.fingers):
            if f == "little":
                continue
            for k, a in enumerate("xyz"):
                d[f"{f}_tip_{a}"] = tips[:, j, k]
        rows.append(pd.DataFrame(d))
    df = pd.concat(rows, ignore_index=True)
    df.to_csv(tmp_path / "tips.csv", index=False)
    df.sample(frac=1.0, random_state=2).to_parquet(tmp_path / "tips.parquet")   # stored out of order
    out = {}
    for ext in ("csv", "parquet"):
        ds = tmp_path / f"ds-{ext}"
        code, o, err = run_cli("fit", "retarget", "--fingertips", str(tmp_path / f"tips.{ext}"), "--out", str(ds),
                               "--robot", "dexmart", "--no-smooth")
        assert code == 0, err
        out[ext] = io.read_table(ds / "retarget" / "dexmart.parquet")
        assert "finger lengths measured from open-hand frames of 2 subject(s)" in err + o
        obj = io.pinned_path(ds / "retarget" / "dexmart.parquet").parents[1]
        assert sorted(p.name for p in obj.iterdir()) == ["retarget"], "only the table in the snapshot"
    pd.testing.assert_frame_equal(out["csv"], out["parquet"], check_exact=True)
    assert out["csv"]["little_err_m"].isna().all() and out["csv"]["residual_m"].notna().all()


def test_millimetre_fingertips_refused_before_solving(run_cli, tmp_path):
    d = pd.DataFrame({"subject": ["A"] * 3, "sample": [0, 1, 2], **{f"index_tip_{a}": [0.01, 0.02, 900.0] for a in "xyz"}})
    d.to_parquet(tmp_path / "mm.parquet")
    code, out, err = run_cli("fit", "retarget", "--fingertips", str(tmp_path / "mm.parquet"), "--out", str(tmp_path / "ds"),
                             "--robot", "dexmart")
    assert code != 0 and ("mm.parquet, row index 2: expected fingertip coordinates in metres (|x| < 2 m), found 900 in "
                          "column 'index_tip_x' (millimetres? divide by 1000)") in err
    assert not (tmp_path / "ds" / "retarget").exists()


def _bad(d, column, values, rows=None):
    d = d.copy()
    if column is not None:
        d[column] = pd.Series(values, dtype=object if any(isinstance(v, str) or v is None for v in values) else None)
    return d if rows is None else d.iloc[rows].reset_index(drop=True)


# (column, values, rows taken, the message's row index in the Parquet file) -> message after the location
BAD_VALUES = {
    "text-coordinate": ("index_tip_y", ["0.01", "0.02", "x", "0.03"], None, 2,
                        {"parquet": "expected numbers (metres) in column 'index_tip_y', found 'x'",
                         "csv": "expected a number in column 'index_tip_y' (double), found 'x'"}),
    "fractional-sample": ("sample", [0, 1, 2.5, 3], None, 2, "expected integer sample ids in column 'sample', found 2.5"),
    # the row as stored, not its place after sorting (an empty subject used to sort last: line 5 / the last row)
    "empty-subject": ("subject", ["A", None, "A", "A"], None, 1, "expected a subject id in column 'subject', found an empty value"),
    "empty-trial": ("trial", ["t", "t", None, "t"], None, 2, "expected a trial id in column 'trial', found an empty value"),
    "empty-frame": ("frame", [0, 1, None, 3], None, 2, "expected integer frame ids in column 'frame', found an empty value"),
    "partial-nan": ("index_tip_x", [0.01, np.nan, 0.03, 0.04], None, 1,
                    "expected all of index_tip_x, index_tip_y, index_tip_z (a fingertip) or none of them (a missing "
                    "detection of the index), found index_tip_x empty"),
    "inf": ("thumb_tip_z", [0.01, 0.02, 0.03, -np.inf], None, 3, "expected a finite coordinate (metres) in column "
            "'thumb_tip_z', found -inf (an overflow or division by zero upstream?"),
    "duplicated-row": (None, None, [0, 1, 1, 2, 3], 2, "expected a unique frame per subject/session/trial, found frame 1 of "
                       "subject 'A', trial 't' again (first at {at1}); remove the duplicate row"),
    "frame-twice": ("frame", [0, 1, 1, 3], None, 2, "expected a unique frame per subject/session/trial, found frame 1"),
    "frame-twice-unsorted": ("frame", [3, 1, 0, 1], None, 3, "expected a unique frame per subject/session/trial, found frame 1"),
}


@pytest.mark.parametrize("ext", ["parquet", "csv"])
@pytest.mark.parametrize("case", list(BAD_VALUES), ids=list(BAD_VALUES))
def test_bad_fingertip_values_name_their_line_and_write_nothing(run_cli, tmp_path, case, ext):
    column, values, rows, at, message = BAD_VALUES[case]
    d = pd.DataFrame({"subject": ["A"] * 4, "trial": ["t"] * 4, "sample": [0, 1, 2, 3], "frame": [0, 1, 2, 3],
                      **{f"{f}_tip_{a}": [0.01, 0.02, 0.03, 0.04] for f in ("thumb", "index") for a in "xyz"}})
    d = _bad(d, column, values, rows)
    src = tmp_path / f"tips.{ext}"
    d.to_parquet(src) if ext == "parquet" else d.to_csv(src, index=False)
    loc = (lambda r: f":{r + 2}") if ext == "csv" else (lambda r: f", row index {r}")
    message = (message[ext] if isinstance(message, dict) else message).format(at1="line 3" if ext == "csv" else "row index 1")
    err = _refused(run_cli, tmp_path, src)
    assert f"tips.{ext}{loc(at)}: {message}" in err, err


def test_frames_unique_across_files_and_without_a_frame_column(run_cli, tmp_path):
    d = _tips_df(n=6)
    (tmp_path / "dir").mkdir()
    d.iloc[:4].to_parquet(tmp_path / "dir" / "a.parquet")
    d.iloc[3:].to_parquet(tmp_path / "dir" / "b.parquet")   # frame 3 in both files: a duplicate across two runs
    err = _refused(run_cli, tmp_path, tmp_path / "dir")
    assert (f"dir/b.parquet, row index 0: expected a unique frame per subject/session/trial, found frame 3 of subject "
            f"'A', trial 't1' again (first at {tmp_path / 'dir'}/a.parquet, row index 3)") in err
    d = _tips_df(n=5).drop(columns=["frame"]).assign(sample=0)   # sample numbers the frames without a frame column
    d.to_csv(tmp_path / "s.csv", index=False)
    err = _refused(run_cli, tmp_path, tmp_path / "s.csv")
    assert "s.csv:3: expected a unique sample per subject/session/trial, found sample 0 of subject 'A', trial 't1' again" in err
    assert "(without a frame column, sample numbers the frames)" in err


@pytest.mark.parametrize("kind", ["empty-parquet", "header-only-csv", "all-nan"])
def test_tables_without_rows_or_fingertips_say_so(run_cli, tmp_path, kind):
    d = _tips_df()
    if kind == "all-nan":
        for c in d.columns:
            if "_tip_" in c:
                d[c] = np.nan
        d.to_parquet(src := tmp_path / "tips.parquet")
        want = "tips.parquet: expected a finite fingertip in at least one row, found none in 6 row(s)"
    elif kind == "empty-parquet":
        d.iloc[:0].to_parquet(src := tmp_path / "tips.parquet")
        want = "tips.parquet: expected fingertip rows, found none"
    else:
        d.iloc[:0].to_csv(src := tmp_path / "tips.csv", index=False)
        want = "tips.csv: expected fingertip rows, found none"
    err = _refused(run_cli, tmp_path, src)
    assert want in err and "is a finger of" not in err


# --------------------------------------------------------------------------- the solver's continuation, directly
@pytest.mark.parametrize("levels", [{}, {"chunk": 8, "coarse_stride": 512}])
def test_solve_sequence_continues_bitwise_across_any_cut(levels):
    """The default warm-start levels and the short ones used before the coupled solve (ik.SMOOTHED_CHUNK)."""
    h = load_hand("dexmart")
    n = 1000
    t = np.linspace(0, 4 * np.pi, n)[:, None]
    q = np.clip(h.mid() + 0.3 * np.sin(t * np.linspace(0.5, 1.5, h.n_joints)), h.lower, h.upper)
    tg = h.fingertips(q)
    seq = np.zeros(n)
    whole = solve_sequence(h, tg, h.fingers, seq, **levels)
    for cut in (256, 300, 513, 999):
        a = solve_sequence(h, tg[:cut], h.fingers, seq[:cut], **levels)
        hist = {p: (a.q[p], a.residual[p]) for p in continuation_anchors(cut, **levels)}
        b = solve_sequence(h, tg[cut:], h.fingers, seq[cut:], pos0=cut, history=hist, **levels)
        np.testing.assert_array_equal(np.vstack([a.q, b.q]), whole.q)
        np.testing.assert_array_equal(np.r_[a.iterations, b.iterations], whole.iterations)


def test_continuation_anchors_are_the_sources_of_every_level():
    # the last frame, and the last multiple of each level's source spacing: 64, 128, 256 frames (the defaults)
    assert continuation_anchors(1000) == [768, 896, 960, 999]
    assert continuation_anchors(1000, 8, 1024) == [0, 512, 768, 896, 960, 992, 999]   # 16, 32, ... 1024 frames
    with pytest.raises(ValueError, match="coarse_stride = chunk x a power of two"):
        solve_sequence(load_hand("dexmart"), np.zeros((4, 3, 3)), ("thumb", "index", "middle"), np.zeros(4),
                       chunk=8, coarse_stride=24)


def test_solve_tasks_continues_across_a_chunk_boundary():
    from handpipe.stages.ik import Point, VectorTask

    h = load_hand("human24")
    n = 256
    q = np.clip(h.mid() + 0.3 * np.sin(np.linspace(0, 3, n))[:, None], h.lower, h.upper)
    tasks = [VectorTask(Point("palm"), Point("tip", f)) for f in h.fingers]
    tg = h.fingertips(q)
    start = np.broadcast_to(h.mid(), q.shape)
    seq = np.zeros(n)
    whole = solve_tasks(h, tasks, tg, np.ones((n, 5)), start, seq, step_weight=0.05, chunk=64)
    a = solve_tasks(h, tasks, tg[:128], np.ones((128, 5)), start[:128], seq[:128], step_weight=0.05, chunk=64)
    b = solve_tasks(h, tasks, tg[128:], np.ones((128, 5)), start[128:], seq[128:], step_weight=0.05, chunk=64,
                    pos0=128, q_before=a.q[-1])
    # chunks are solved one after another in both: the same problems, the same solution
    np.testing.assert_allclose(np.vstack([a.q, b.q]), whole.q, atol=1e-9, rtol=0)


def test_csv_to_parquet_in_batches(tmp_path):
    """A CSV converted batch by batch: ids stay text whatever a batch looks like, a column that gains blanks later keeps
    its type (nulls), coordinates are float64; a value that does not fit is one line naming the file's line."""
    import pyarrow.parquet as pq

    n = 250
    df = pd.DataFrame({"subject": ["01"] * 100 + ["B"] * 150, "frame": np.arange(n), "open_hand": np.arange(n) < 3,
                       "thumb_tip_x": np.r_[np.zeros(100), np.linspace(0, 0.1, 150)]})
    df["frame"] = df["frame"].astype(object)
    df.loc[180, "frame"] = None
    df.to_csv(tmp_path / "a.csv", index=False)
    assert io.csv_to_parquet(tmp_path / "a.csv", tmp_path / "a.parquet", strings=("subject",),
                             floats=lambda c: c.endswith("_x"), batch_rows=64) == n
    t = pq.read_table(tmp_path / "a.parquet")
    assert [str(f.type) for f in t.schema] == ["string", "int64", "bool", "double"]
    assert t.column("subject").to_pylist() == df["subject"].tolist() and t.column("frame").null_count == 1
    np.testing.assert_array_equal(t.column("thumb_tip_x").to_numpy(), df["thumb_tip_x"].to_numpy())
    (tmp_path / "b.csv").write_text("subject,frame\n" + "A,1\n" * 70 + "A,x1\n")
    with pytest.raises(io.InputError, match=r"b\.csv:72: expected a number in column 'frame'.*'x1'"):
        io.csv_to_parquet(tmp_path / "b.csv", tmp_path / "b.parquet", strings=("subject",), batch_rows=64)
    (tmp_path / "c.csv").write_text("subject,frame\nA,1\nA,2,3\n")
    with pytest.raises(io.InputError, match=r"c\.csv:3: expected 2 fields \(as the header has\), found 3") as e:
        io.csv_to_parquet(tmp_path / "c.csv", tmp_path / "c.parquet")
    assert "\n" not in str(e.value)
    # a line cut short: refused the same way (pandas would fill its missing fields with NaN), also past the first block
    (tmp_path / "s.csv").write_text("subject,frame,thumb_tip_x\n" + "A,1,0.1\n" * 200 + "A,2\n" + "A,3,0.1\n")
    with pytest.raises(io.InputError, match=r"s\.csv:202: expected 3 fields \(as the header has\), found 2"):
        io.csv_to_parquet(tmp_path / "s.csv", tmp_path / "s.parquet", strings=("subject",), batch_rows=64)
    (tmp_path / "h.csv").write_text("subject,thumb_tip_x\n")
    assert io.csv_to_parquet(tmp_path / "h.csv", tmp_path / "h.parquet", strings=("subject",), floats=lambda c: c.endswith("_x")) == 0
    assert pq.read_table(tmp_path / "h.parquet").num_rows == 0


# --------------------------------------------------------------------------- bad fingertips tables (one line, nothing written)
def _tips_df(n=6, subject="A", trial="t1"):
    return pd.DataFrame({"subject": [subject] * n, "trial": [trial] * n, "frame": np.arange(n), "sample": np.arange(n),
                         **{f"{f}_tip_{a}": np.linspace(0.01, 0.05, n) for f in ("thumb", "index") for a in "xyz"}})


def _refused(run_cli, tmp_path, src, *extra):
    ds = tmp_path / "ds-out"
    code, out, err = run_cli("fit", "retarget", "--fingertips", str(src), "--out", str(ds), "--robot", "dexmart",
                             "--no-smooth", *extra)
    assert code == 1 and len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err and not (ds / "retarget").exists()
    return err.strip()


def test_truncated_parquet_part_of_a_table_directory_is_one_line_naming_it(run_cli, tmp_path):
    d = tmp_path / "tips"
    d.mkdir()
    _tips_df(subject="A").to_parquet(d / "a.parquet")
    _tips_df(subject="B").to_parquet(d / "b.parquet")
    data = (d / "b.parquet").read_bytes()
    (d / "b.parquet").write_bytes(data[:len(data) // 2])
    err = _refused(run_cli, tmp_path, d)
    assert f"{d / 'b.parquet'}: expected a Parquet file, found a truncated or corrupt one" in err
    # io's readers of a table directory: the same line, never the good parts alone (a dataset scan used to skip it)
    for read in (io.read_table, io.count_rows, lambda p: io.read_table_decimated(p, 4)):
        with pytest.raises(io.InputError, match=r"b\.parquet: expected a Parquet file, found a truncated or corrupt one"):
            read(d)


@pytest.mark.parametrize("names", [("thumb_x", "thumb_y", "thumb_z"), ("Thumb_Tip.X", "Thumb_Tip.Y", "Thumb_Tip.Z")])
def test_fingertip_columns_under_other_names_are_refused_naming_them(run_cli, tmp_path, names):
    d = _tips_df().rename(columns=dict(zip([f"thumb_tip_{a}" for a in "xyz"], names)))
    d.to_csv(tmp_path / "tips.csv", index=False)
    err = _refused(run_cli, tmp_path, tmp_path / "tips.csv")
    assert (f"tips.csv: expected the thumb fingertip as columns thumb_tip_x, thumb_tip_y, thumb_tip_z, found "
            f"{', '.join(names)}") in err


def test_summary_counts_the_frames_without_any_fingertip(run_cli, tmp_path):
    """RGB-D frames where no fingertip was detected are rows of NaN: the summary says how many, and its reached and
    within-tolerance numbers are over the frames with fingertips (the same denominator for both)."""
    h = load_hand("dexmart")
    q = np.clip(h.mid() + 0.1 * np.sin(np.linspace(0, 2, 10))[:, None], h.lower, h.upper)
    tips = h.fingertips(q)
    d = {"subject": "A", "trial": "t1", "frame": np.arange(10), "sample": np.arange(10)}
    for j, f in enumerate(h.fingers):
        for k, a in enumerate("xyz"):
            d[f"{f}_tip_{a}"] = np.where(np.arange(10) % 3 == 0, np.nan, tips[:, j, k])   # frames 0, 3, 6, 9: none
    pd.DataFrame(d).to_parquet(tmp_path / "tips.parquet")
    ds = tmp_path / "ds"
    code, out, err = run_cli("fit", "retarget", "--fingertips", str(tmp_path / "tips.parquet"), "--out", str(ds),
                             "--robot", "dexmart", "--align", "none", "--no-scale", "--no-smooth")
    assert code == 0, err
    assert "10 frames (4 without any fingertip: written as rows of NaN, not solved)" in out
    assert "reached 6/6 frames with fingertips" in out
    assert "100.0 % of the 6 frames with fingertips with every fingertip within 1 mm" in out
    assert _summary(ds)["frames_without_tips"] == 4
