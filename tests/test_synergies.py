"""Postural synergies: PCA round trips, streaming moments, sign convention, ranges, trajectories,
the West & Hogan reference values, and the ``handpipe fit synergies`` / ``compare-synergies`` CLI."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import scipy.io as sio

from handpipe.pipeline import io
from handpipe.pipeline.errors import HandpipeError
from handpipe.schemas import HUMAN24_JOINTS
from handpipe.stages.compare import compare_loadings, principal_angles
from handpipe.stages.synergies import Moments, Synergies, reach_to_grasp, sign_convention, weight_ranges

J24 = list(HUMAN24_JOINTS)
FAMILIES = ("circular_power", "prismatic_precision", "prismatic_power")  # the grasps of the make_glove fixture


def human24_limits():
    from handpipe.stages.handmodel import load_hand
    h = load_hand("human24")
    return np.asarray(h.lower, float), np.asarray(h.upper, float)


# --------------------------------------------------------------------------- maths
def test_pca_roundtrips_and_weights():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(500, 10)) @ rng.normal(size=(10, 10)) + 3.0
    for standardize in (False, True):
        syn = Synergies(n_components=10, standardize=standardize).fit(X)
        # all components: inverse transform recovers the data
        np.testing.assert_allclose(syn.inverse_transform(syn.transform(X)), X, atol=1e-10)
        # a posture built as c̄ + s⊙Eα returns α
        syn3 = Synergies(n_components=3, standardize=standardize).fit(X)
        alpha = rng.normal(size=(20, 3))
        np.testing.assert_allclose(syn3.transform(syn3.inverse_transform(alpha)), alpha, atol=1e-10)
        # eigenvalues are the variances of the weights
        a_all = syn.transform(X)
        np.testing.assert_allclose(a_all.var(axis=0, ddof=1), syn.eigenvalues_, rtol=1e-9)
        assert np.isclose(syn.explained_variance_ratio_.sum(), 1.0)


def test_reconstruction_error_falls_with_k():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(300, 8)) @ rng.normal(size=(8, 8))
    errs = [Synergies(n_components=k).fit(X).reconstruction_error(X)[0].mean() for k in range(1, 9)]
    assert all(b <= a + 1e-12 for a, b in zip(errs, errs[1:])) and errs[-1] < 1e-10


def test_streaming_moments_equal_batch_fit_and_svd():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(10_000, 24)) @ rng.normal(size=(24, 24)) * 0.1 + 0.5
    m = Moments.zeros(24)
    for part in np.array_split(X, 37):
        m = m + Moments.of(part)
    np.testing.assert_allclose(m.mean, X.mean(axis=0), atol=1e-12)
    np.testing.assert_allclose(m.cov, np.cov(X, rowvar=False), atol=1e-12)
    a = Synergies(solver="svd").fit(X)
    b = Synergies(solver="moments").fit_moments(m)
    c = Synergies()
    for part in np.array_split(X, 5):
        c.partial_fit(part)
    for other in (b, c):
        np.testing.assert_allclose(other.explained_variance_ratio_, a.explained_variance_ratio_, atol=1e-12)
        np.testing.assert_allclose(np.abs(np.sum(other.components_[:20] * a.components_[:20], axis=1)), 1.0, atol=1e-8)
        # the sign convention makes the two solvers agree exactly in sign too
        np.testing.assert_allclose(other.components_[:20], a.components_[:20], atol=1e-6)
    # removing a part of the rows gives the moments of the rest
    rest = m - Moments.of(X[:1234])
    np.testing.assert_allclose(rest.cov, np.cov(X[1234:], rowvar=False), atol=1e-11)


def test_sign_convention_is_deterministic():
    rng = np.random.default_rng(4)
    C = rng.normal(size=(5, 7))
    s = sign_convention(C)
    assert (s.sum(axis=1) > 0).all()
    np.testing.assert_array_equal(sign_convention(-C), s)
    X = rng.normal(size=(200, 7))
    a, b = Synergies().fit(X), Synergies().fit(X.copy())
    np.testing.assert_array_equal(a.components_, b.components_)


def test_weight_ranges_interval_and_polytope():
    rng = np.random.default_rng(5)
    X = rng.uniform(-0.5, 0.5, size=(400, 6)) @ np.diag([1, 0.8, 0.6, 0.4, 0.2, 0.1])
    syn = Synergies(n_components=2).fit(X)
    lo, hi = np.full(6, -0.6), np.full(6, 0.6)
    r = weight_ranges(syn, lo, hi, syn.transform(X))
    for k in range(2):
        amin, amax = r.loc[k, "alpha_min_limits"], r.loc[k, "alpha_max_limits"]
        alpha = np.zeros((1, 2))
        for a in (amin, amax):
            alpha[0, k] = a
            q = syn.inverse_transform(alpha)[0]
            assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)
            assert np.isclose(np.abs(q).max(), 0.6)  # a limit is active at the extreme
        # the polytope range (other weights free) contains the single-synergy range
        assert r.loc[k, "alpha_min_polytope"] <= amin + 1e-9 and r.loc[k, "alpha_max_polytope"] >= amax - 1e-9
        assert r.loc[k, "alpha_min_data"] <= r.loc[k, "alpha_max_data"]
    assert weight_ranges(syn, None, None)["alpha_min_limits"].isna().all()


def test_reach_to_grasp_linear_interpolation():
    rng = np.random.default_rng(6)
    syn = Synergies(n_components=3).fit(rng.normal(size=(100, 5)))
    ag = np.array([[1.0, 2.0, 3.0], [-1.0, 0.0, 0.5]])
    ao = np.array([0.5, -0.5, 0.0])
    tr = reach_to_grasp(syn, ag, ao, 3.0, 3.0, 10.0)
    n = 61
    assert len(tr["t"]) == 2 * n
    t0 = tr["t"][:n]
    a0 = tr["alpha"][:n]
    np.testing.assert_allclose(a0[0], 0)
    np.testing.assert_allclose(a0[t0 == 3.0][0], ao)
    np.testing.assert_allclose(a0[-1], ag[0])
    np.testing.assert_allclose(tr["alpha"][n + 45], ao + 0.5 * (ag[1] - ao))  # half way through the closing
    np.testing.assert_allclose(tr["joints"], syn.inverse_transform(tr["alpha"]))


def test_principal_angles():
    rng = np.random.default_rng(7)
    Q = np.linalg.qr(rng.normal(size=(10, 10)))[0]
    A, B = Q[:, :3], Q[:, [0, 1, 5]]
    th = principal_angles(A, B)
    np.testing.assert_allclose(th, [0, 0, np.pi / 2], atol=1e-10)
    names = [f"j{i}" for i in range(10)]
    perm = rng.permutation(10)
    t = compare_loadings(A, names, B[perm], [names[i] for i in perm], 3)
    np.testing.assert_allclose(t["principal_angle"], [0, 0, np.pi / 2], atol=1e-10)
    assert np.isclose(t["subspace_similarity"].iloc[0], 2 / 3)
    assert np.allclose(compare_loadings(A, names, A @ np.linalg.qr(rng.normal(size=(3, 3)))[0], names, 3)["principal_angle"], 0, atol=1e-7)


# --------------------------------------------------------------------------- West & Hogan reference
def _wh(shared, name):
    p = shared / "west-hogan-synergies" / f"{name}.mat"
    if not p.exists():
        pytest.skip(f"{p} not present")
    return sio.loadmat(p)[name]


def test_west_hogan_vaf_and_synergies(shared_data):
    X, V, VAF = (_wh(shared_data, n) for n in ("X_R2G_bySubject", "V_R2G_bySubject", "VAF_R2G_bySubject"))
    # their SVD is mean-centred: VAF = s²/Σs² of X − mean, V the right singular vectors
    for s in range(X.shape[2]):
        syn = Synergies().fit(X[:, :, s])
        np.testing.assert_allclose(syn.explained_variance_ratio_, VAF[:, s], atol=1e-4)
        cos = np.abs(np.sum(syn.components_ * V[:, :, s].T, axis=1))
        np.testing.assert_allclose(cos, 1.0, atol=1e-6)
        # the streaming path gives the same answer
        m = Moments.zeros(23)
        for part in np.array_split(X[:, :, s], 7):
            m = m + Moments.of(part)
        np.testing.assert_allclose(Synergies().fit_moments(m).explained_variance_ratio_, VAF[:, s], atol=1e-10)


def test_west_hogan_r2g_vs_manipulation_angles(shared_data):
    R = _wh(shared_data, "X_R2G_bySubject")
    M = _wh(shared_data, "X_Manipulation_bySubject")
    names = [f"dof{i}" for i in range(23)]
    same, diff = [], []
    for k in range(R.shape[2]):  # per subject
        half = compare_loadings(Synergies().fit(R[:2000, :, k]).components_.T, names,
                                Synergies().fit(R[2000:, :, k]).components_.T, names, 3)
        task = compare_loadings(Synergies().fit(R[:, :, k]).components_.T, names,
                                Synergies().fit(M[:, :, k]).components_.T, names, 3)
        same.append(half["subspace_similarity"].iloc[0])
        diff.append(task["subspace_similarity"].iloc[0])
    same, diff = np.array(same), np.array(diff)
    assert ((0 < diff) & (diff <= 1) & (0 < same) & (same <= 1)).all()
    # two halves of one reach-to-grasp recording share their synergies more than reaching shares them with
    # manipulation (West & Hogan: the two tasks use different subspaces) — for all subjects but one
    # (subject 5's halves differ more), and clearly on the median
    assert (same > diff).sum() >= R.shape[2] - 1
    assert np.median(same) > np.median(diff) + 0.1


def test_cli_fit_synergies_grouped(run_cli, make_glove, write_dataset, tmp_path):
    ds = write_dataset(tmp_path)
    code, out, err = run_cli("fit", "synergies", "--in", str(ds), "--group-by", "grasp", "--components", "2", "--phase", "hold")
    assert code == 0, err
    base = ds / "synergies" / "glove"
    syn = io.read_table(base / "synergies.parquet")
    assert set(syn["component"]) == set(range(1, 25)) and syn["kept"].sum() == 2 * 24
    w = io.read_table(base / "synergy_weights.parquet")
    assert len(w) == 3 and list(w["grasp"]) == sorted(FAMILIES) and (w["n_subjects"] == 4).all()
    assert {"alpha_1", "alpha_2"} <= set(w.columns)
    # C = mean over subjects of each subject's mean hold posture, recomputed here
    df = make_glove()
    hold = df[df["phase"] == "hold"]
    C = hold.groupby(["grasp", "subject"])[J24].mean().groupby("grasp").mean().loc[sorted(FAMILIES)].to_numpy()
    mean = syn[syn["component"] == 1].set_index("joint").loc[J24, "mean"].to_numpy()
    np.testing.assert_allclose(mean, C.mean(axis=0), atol=1e-12)
    fit = Synergies.from_frame(syn)
    np.testing.assert_allclose(w[["alpha_1", "alpha_2"]].to_numpy(), fit.transform(C, 2), atol=1e-10)
    r = io.read_table(base / "synergy_ranges.parquet")
    assert len(r) == 2 and r["alpha_min_limits"].notna().all()
    tr = io.read_table(base / "synergy_trajectories.parquet")
    assert len(tr) == 3 * 61 and set(J24) <= set(tr.columns)
    # rerun: skipped; --force: identical files
    code, out, err = run_cli("fit", "synergies", "--in", str(ds), "--group-by", "grasp", "--components", "2", "--phase", "hold")
    assert code == 0 and "skipped" in err
    before = (base / "synergies.parquet").read_bytes()
    code, _, err = run_cli("fit", "synergies", "--in", str(ds), "--group-by", "grasp", "--components", "2", "--phase", "hold", "--force")
    assert code == 0, err
    assert pd.read_parquet(base / "synergies.parquet").equals(pd.read_parquet(pd.io.common.BytesIO(before)))


def test_cli_frame_level_streams_and_matches_in_memory(run_cli, make_glove, write_dataset, tmp_path, monkeypatch):
    from handpipe.pipeline import cmd_synergies

    monkeypatch.setattr(cmd_synergies, "BATCH_ROWS", 257)  # many small batches
    df = make_glove()
    df.loc[5, "index_pip"] = np.nan  # a bad row is left out and counted
    ds = write_dataset(tmp_path, df)
    code, out, err = run_cli("fit", "synergies", "--in", str(ds), "--name", "frames", "--components", "4")
    assert code == 0, err
    assert "1 rows with NaN" in err
    base = ds / "synergies" / "frames"
    syn = Synergies.from_frame(io.read_table(base / "synergies.parquet"))
    good = io.read_table(ds / "glove")
    good = good[good[J24].notna().all(axis=1)]
    ref = Synergies(n_components=4).fit(good[J24].to_numpy())
    np.testing.assert_allclose(syn.explained_variance_ratio_, ref.explained_variance_ratio_, atol=1e-12)
    np.testing.assert_allclose(syn.components_[:4], ref.components_[:4], atol=1e-8)
    w = io.read_table(base / "synergy_weights.parquet")
    assert len(w) == len(good)
    np.testing.assert_allclose(w[[f"alpha_{k}" for k in range(1, 5)]].to_numpy(), ref.transform(good[J24].to_numpy()), atol=1e-8)
    tr = io.read_table(base / "synergy_trajectories.parquet")
    assert sorted(set(tr["grasp"])) == sorted(FAMILIES)
    # each trajectory ends at the grasp's mean posture projected on the K synergies
    for g in FAMILIES:
        end = tr[tr["grasp"] == g].sort_values("t").iloc[-1]
        target = ref.inverse_transform(ref.transform(good[good["grasp"] == g][J24].to_numpy().mean(axis=0)[None]))[0]
        np.testing.assert_allclose(end[J24].to_numpy(dtype=float), target, atol=1e-9)


def test_cli_direct_table_and_compare(run_cli, make_glove, tmp_path):
    df = make_glove()
    a = tmp_path / "a.parquet"
    df[df["subject"].isin(["S01", "S02"])][["subject", "grasp"] + J24[:10]].to_parquet(a)
    b = tmp_path / "b.csv"
    df[df["subject"].isin(["S03", "S04"])][["subject", "grasp"] + J24[:10]].to_csv(b, index=False)
    for p, o in ((a, "fa"), (b, "fb")):
        code, out, err = run_cli("fit", "synergies", "--in", str(p), "--joints", ",".join(J24[:10]), "--out", str(tmp_path / o))
        assert code == 0, err
    assert (tmp_path / "fa" / "synergies.parquet").is_file() and not [p for p in (tmp_path / "fa").iterdir() if p.name.startswith(".")]
    assert io.read_table(tmp_path / "fa" / "synergy_ranges.parquet")["alpha_min_limits"].isna().all()  # no limits for direct tables
    code, out, err = run_cli("fit", "compare-synergies", str(tmp_path / "fa"), str(tmp_path / "fb"), "--out", str(tmp_path / "cmp.parquet"))
    assert code == 0, err
    t = io.read_table(tmp_path / "cmp.parquet")
    assert len(t) == 3 and (np.diff(t["principal_angle"]) >= 0).all()
    assert t["subspace_similarity"].iloc[0] > 0.5  # same generating structure in both groups
    # different joints: one-line error
    code, out, err = run_cli("fit", "synergies", "--in", str(a), "--joints", ",".join(J24[:6]), "--out", str(tmp_path / "fc"))
    code, out, err = run_cli("fit", "compare-synergies", str(tmp_path / "fa"), str(tmp_path / "fc"), "--out", str(tmp_path / "x.parquet"))
    assert code == 1 and "same joints" in err and len(err.strip().splitlines()) == 1


def test_cli_compare_out_is_one_file_and_deletes_nothing(run_cli, make_glove, tmp_path):
    """--out is the comparison table's FILE.parquet: an existing folder (with the user's files) is refused and left
    whole, a .csv or another suffix is refused (no folder named cmp.csv), an existing file that is not a
    synergy_comparison table is refused and kept; an earlier comparison is replaced.  One line naming --out each."""
    df = make_glove(n_subjects=2)
    a = tmp_path / "a.parquet"
    df[J24[:8]].to_parquet(a)
    for o in ("fa", "fb"):
        code, _, err = run_cli("fit", "synergies", "--in", str(a), "--joints", ",".join(J24[:8]), "--out", str(tmp_path / o),
                               "--no-weights")
        assert code == 0, err
    fa, fb = str(tmp_path / "fa"), str(tmp_path / "fb")
    d = tmp_path / "results"
    (d / "sub").mkdir(parents=True)
    (d / "notes.txt").write_text("mine")
    (d / "sub" / "x.txt").write_text("mine too")
    victim = tmp_path / "victim.py"
    victim.write_text("print('keep me')\n")
    for bad, want in ((d, "is a directory, expected a file path"), (tmp_path / "cmp.csv", "expected a .parquet file path"),
                      (victim, "expected a .parquet file path"), (tmp_path / "no" / "c.parquet", "does not exist"),
                      (tmp_path / "fa" / "synergies.parquet", "not a synergy_comparison table")):
        before = (tmp_path / "fa" / "synergies.parquet").read_bytes()
        code, out, err = run_cli("fit", "compare-synergies", fa, fb, "--out", str(bad))
        assert code == 1, (bad, out, err)
        line, = err.strip().splitlines()
        assert line.startswith(f"error: --out {bad}") and want in line, line
        assert (tmp_path / "fa" / "synergies.parquet").read_bytes() == before
    assert sorted(p.relative_to(d).as_posix() for p in d.rglob("*")) == ["notes.txt", "sub", "sub/x.txt"]
    assert victim.read_text() == "print('keep me')\n" and not (tmp_path / "cmp.csv").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]   # no temp siblings left
    cmp = tmp_path / "cmp.parquet"
    for _ in range(2):   # a new file, then its own earlier output replaced
        code, out, err = run_cli("fit", "compare-synergies", fa, fb, "--out", str(cmp))
        assert code == 0, err
        assert cmp.is_file() and len(io.read_table(cmp)) == 3


def test_cli_compare_retarget_onto_checks_joints_first(run_cli, make_glove, write_dataset, tmp_path, monkeypatch):
    """B over other joints than the robot's: refused before A's postures are retargeted (the slow step)."""
    from handpipe.stages import compare

    ds = write_dataset(tmp_path, make_glove(n_subjects=2))
    code, _, err = run_cli("fit", "synergies", "--in", str(ds), "--name", "human", "--no-weights")
    assert code == 0, err

    def boom(*a, **k):
        raise AssertionError("retargeted before the joints were checked")
    monkeypatch.setattr(compare, "map_postures", boom)
    code, out, err = run_cli("fit", "compare-synergies", str(ds / "synergies" / "human"), str(ds / "synergies" / "human"),
                             "--retarget-onto", "dexmart", "--out", str(tmp_path / "c.parquet"))
    assert code == 1, out + err
    line, = err.strip().splitlines()
    assert "same joints" in line and "--retarget-onto dexmart" in line, line
    assert not (tmp_path / "c.parquet").exists()


def test_cli_compare_in_dataset_and_errors(run_cli, write_dataset, tmp_path):
    ds = write_dataset(tmp_path)
    for name, sub in (("ga", "S01,S02"), ("gb", "S03,S04"), ("gc", "S01,S02")):
        code, _, err = run_cli("fit", "synergies", "--in", str(ds), "--name", name, "--phase", "hold", "--no-weights",
                               "--where", f"subject={sub}")
        assert code == 0, err
    w = io.read_table(ds / "synergies" / "ga" / "synergies.parquet")
    ref = Synergies().fit(io.read_table(ds / "glove").query("phase == 'hold' and subject in ['S01', 'S02']")[J24].to_numpy())
    np.testing.assert_allclose(w.groupby("component")["explained_variance_ratio"].first(), ref.explained_variance_ratio_, atol=1e-12)
    code, out, err = run_cli("fit", "compare-synergies", str(ds / "synergies" / "ga"), str(ds / "synergies" / "gc"))
    assert code == 0, err
    t = io.read_table(ds / "synergies" / "comparisons" / "ga__gc.parquet")
    np.testing.assert_allclose(t["principal_angle"], 0, atol=1e-6)  # same rows, same fit
    code, out, err = run_cli("fit", "compare-synergies", str(ds / "synergies" / "ga"), str(ds / "synergies" / "gb"))
    t = io.read_table(ds / "synergies" / "comparisons" / "ga__gb.parquet")
    assert 0 < t["principal_angle"].iloc[0] < np.radians(20) and t["principal_angle"].iloc[-1] > 1e-3  # two subject groups
    code, _, err = run_cli("fit", "synergies", "--in", str(ds), "--where", "colour=red")
    assert code == 1 and "colour" in err
    code, _, err = run_cli("fit", "synergies", "--in", str(ds), "--where", "subject")
    assert code == 1 and "COLUMN=V1,V2" in err
    code, _, err = run_cli("fit", "synergies", "--in", str(ds), "--joints", "index_pip,nope")
    assert code == 1 and "nope" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli("fit", "synergies", "--in", str(ds), "--group-by", "colour")
    assert code == 1 and "colour" in err
    assert not (ds / "synergies" / "glove").exists()


@pytest.mark.parametrize("cmd", ["synergies", "shm"])
def test_cli_fit_name_is_one_safe_path_component(run_cli, make_glove, write_dataset, tmp_path, cmd):
    """--name becomes synergies/NAME/: '..', '.', 'a/b', a leading '.' are refused (one line naming --name and the
    allowed form) before anything is written; the dataset stays whole (dataset check: nothing to repair)."""
    ds = write_dataset(tmp_path, make_glove(n_subjects=2, trials_per_grasp=1, frames=40))
    for bad in ("../../escape", "..", ".", "a/b", ".hidden", "x/../y", "a..b", "", "sp ace"):
        code, out, err = run_cli("fit", cmd, "--in", str(ds), "--name", bad, "--fingertip-frames", "0") if cmd == "shm" else \
            run_cli("fit", cmd, "--in", str(ds), "--name", bad, "--no-weights")
        assert code == 1, (bad, out, err)
        line, = err.strip().splitlines()
        assert line.startswith("error: --name: expected a name of letters, digits") and repr(bad) in line, line
    assert not (tmp_path / "escape").exists() and not (ds / "synergies").exists() and not (ds / ".handpipe").exists()
    # --table retarget/NAME feeds the default name: it cannot lead out of retarget/ either
    code, _, err = run_cli("fit", cmd, "--in", str(ds), "--table", "retarget/../glove")
    assert code == 1 and "--table" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli("fit", cmd, "--in", str(ds), "--name", "ok_1-a.v2", *(("--fingertip-frames", "0") if cmd == "shm" else ()))
    assert code == 0, err
    assert (ds / "synergies" / "ok_1-a.v2" / ("shm.parquet" if cmd == "shm" else "synergies.parquet")).exists()
    code, out, err = run_cli("dataset", "check", str(ds))
    assert code == 0, out + err


def test_runner_refuses_path_vars_that_leave_their_folder(tmp_path):
    """The runner's guard behind every {placeholder} of an output path (robot names from model files, fit names)."""
    from handpipe.pipeline import runner
    from handpipe.pipeline.errors import HandpipeError

    for bad in ("../x", "..", ".", "a/b", ""):
        with pytest.raises(HandpipeError, match="nothing was written"):
            runner.run_stage("fit.synergies", tmp_path / "ds", {}, [], lambda: {}, path_vars={"fit": bad})
    assert not (tmp_path / "ds").exists()


def test_synergy_postures_retargeted_onto_a_hand(make_glove):
    from handpipe.stages.compare import map_postures, synergy_postures
    from handpipe.stages.handmodel import load_hand

    human = load_hand("human24")
    df = make_glove(n_subjects=2)
    syn = Synergies(n_components=2).fit(df[J24].to_numpy(), J24)
    lo, hi = human24_limits()
    P = synergy_postures(syn, 5, None, lo, hi)
    assert P.shape == (10, 24) and np.all(P >= lo - 1e-12) and np.all(P <= hi + 1e-12)
    # onto the human model itself: every fingertip target is reachable, so the IK must reach it
    Q, resid, fingers = map_postures(P, J24, human, human)
    assert fingers == list(human.fingers) and resid.max() < 1e-3
    np.testing.assert_allclose(human.fingertips(Q), human.fingertips(P), atol=1e-3)


def test_cli_compare_retarget_onto_robot(run_cli, make_glove, write_dataset, tmp_path):
    from handpipe.stages.handmodel import load_hand

    ds = write_dataset(tmp_path, make_glove(n_subjects=2))
    code, _, err = run_cli("fit", "synergies", "--in", str(ds), "--group-by", "grasp,subject", "--name", "human")
    assert code == 0, err
    robot = load_hand("dexmart")
    q = robot.random_q(400, rng=1, margin=0.1)
    rob = tmp_path / "robot.parquet"
    pd.DataFrame(q, columns=list(robot.joint_names)).to_parquet(rob)
    code, _, err = run_cli("fit", "synergies", "--in", str(rob), "--joints", ",".join(robot.joint_names), "--out", str(tmp_path / "rfit"))
    assert code == 0, err
    code, out, err = run_cli("fit", "compare-synergies", str(ds / "synergies" / "human"), str(tmp_path / "rfit"),
                             "--retarget-onto", "dexmart", "--steps", "5", "--out", str(tmp_path / "cmp.parquet"))
    assert code == 0, err
    assert "fingertip residual" in err
    t = io.read_table(tmp_path / "cmp.parquet")
    assert len(t) == 3 and np.all((t["principal_angle"] >= 0) & (t["principal_angle"] <= np.pi / 2 + 1e-12))
    assert io.table_metadata(tmp_path / "cmp.parquet")["extra"]["postures"] == 15


def test_ranges_ignore_joints_that_never_move():
    """A constant joint sitting on its limit (an unmeasured CMC at 0) must not pin every weight to 0."""
    rng = np.random.default_rng(8)
    X = np.c_[rng.uniform(-0.3, 0.3, size=(300, 3)) @ rng.normal(size=(3, 3)), np.zeros(300)]
    syn = Synergies(n_components=2).fit(X)
    syn.components_[:, 3] = 1e-18  # what the eigensolver leaves for a constant joint
    lo, hi = np.array([-2, -2, -2, 0.0]), np.array([2, 2, 2, 0.0])
    r = weight_ranges(syn, lo, hi)
    assert (r["alpha_max_limits"] - r["alpha_min_limits"] > 0.5).all()
    assert (r["alpha_max_polytope"] - r["alpha_min_polytope"] > 0.5).all()


def test_sklearn_compatible_and_limits_files(run_cli, make_glove, tmp_path):
    from sklearn.base import clone

    rng = np.random.default_rng(9)
    X = rng.normal(size=(50, 4))
    est = clone(Synergies(n_components=2, standardize=True))
    assert est.get_params()["n_components"] == 2
    np.testing.assert_allclose(est.fit_transform(X), est.transform(X))
    df = make_glove(n_subjects=2)
    p = tmp_path / "t.parquet"
    df[["grasp"] + J24[:6]].to_parquet(p)
    (tmp_path / "lim.json").write_text('{"%s": [-1, 2], "%s": [-2, 3]}' % (J24[0], J24[1]))
    pd.DataFrame({"joint": J24[:6], "lower": -5.0, "upper": 5.0}).to_csv(tmp_path / "lim.csv", index=False)
    for lim in ("lim.json", "lim.csv"):
        code, _, err = run_cli("fit", "synergies", "--in", str(p), "--joints", ",".join(J24[:6]), "--limits", str(tmp_path / lim),
                               "--group-by", "grasp", "--components", "2", "--out", str(tmp_path / lim.replace(".", "_")))
        assert code == 0, err
        assert io.read_table(tmp_path / lim.replace(".", "_") / "synergy_ranges.parquet")["alpha_min_limits"].notna().all()
    (tmp_path / "bad.json").write_text('{"%s": [3, 2]}' % J24[0])
    code, _, err = run_cli("fit", "synergies", "--in", str(p), "--joints", ",".join(J24[:6]), "--limits", str(tmp_path / "bad.json"),
                           "--out", str(tmp_path / "bad"))
    assert code == 1 and "lower <= upper" in err and not (tmp_path / "bad").exists()


def test_cli_retarget_and_glove_sensors_tables(run_cli, make_glove, write_dataset, tmp_path):
    """--table retarget/NAME takes the robot's joints and limits; glove_sensors its sensor columns, no limits."""
    from handpipe.stages.handmodel import load_hand

    ds = write_dataset(tmp_path, make_glove(n_subjects=2))
    robot = load_hand("dexmart")
    q = robot.random_q(600, rng=2, margin=0.1)
    d = pd.DataFrame(q, columns=list(robot.joint_names))
    d.insert(0, "subject", np.repeat(["S01", "S02"], 300))
    d.insert(1, "trial", "t1")
    d.insert(2, "grasp", np.tile(["circular_power", "prismatic_power"], 300))
    d["residual"] = 0.0  # extra non-joint columns are ignored
    (ds / "retarget").mkdir()
    d.to_parquet(ds / "retarget" / "dexmart.parquet")
    code, _, err = run_cli("fit", "synergies", "--in", str(ds), "--table", "retarget/dexmart", "--no-weights")
    assert code == 0, err
    syn = io.read_table(ds / "synergies" / "retarget-dexmart" / "synergies.parquet")
    assert list(syn[syn["component"] == 1]["joint"]) == list(robot.joint_names)
    assert io.read_table(ds / "synergies" / "retarget-dexmart" / "synergy_ranges.parquet")["alpha_min_limits"].notna().all()
    code, out, err = run_cli("fit", "shm", "--in", str(ds), "--table", "retarget/dexmart", "--fingertip-frames", "200")
    assert code == 0, err
    shm = io.read_table(ds / "synergies" / "retarget-dexmart" / "shm.parquet")
    assert shm["rms_fingertip_error"].notna().all() and set(shm["model"]) == {f"k{k}" for k in range(1, 16)}
    sens = io.read_table(ds / "glove")[["subject", "session", "trial", "frame", "t", "grasp", "object", "phase"] + J24[:5]]
    sens = sens.rename(columns={j: f"s{i}" for i, j in enumerate(J24[:5])})
    io.write_table(ds / "glove_sensors", sens, "glove_sensors")
    code, out, err = run_cli("fit", "synergies", "--in", str(ds), "--table", "glove_sensors", "--group-by", "grasp", "--components", "2")
    assert code == 0, err
    s2 = io.read_table(ds / "synergies" / "glove_sensors" / "synergies.parquet")
    assert set(s2["joint"]) == {f"s{i}" for i in range(5)}
    assert io.read_table(ds / "synergies" / "glove_sensors" / "synergy_ranges.parquet")["alpha_min_limits"].isna().all()


def test_retarget_table_of_an_unshipped_robot_uses_its_recorded_model(run_cli, tmp_path):
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    from handpipe.schemas import resource_dir
    from handpipe.stages.handmodel import load_hand

    robot = load_hand("dexmart")
    q = robot.random_q(300, rng=3, margin=0.1)
    t = pa.Table.from_pandas(pd.DataFrame(q, columns=list(robot.joint_names)).assign(subject="S01"), preserve_index=False)
    meta = {"robot": "myhand", "robot_source": str(resource_dir("hands") / "dexmart.json"), "joints": list(robot.joint_names)}
    t = t.replace_schema_metadata({b"handpipe.extra": json.dumps(meta).encode()})
    ds = tmp_path / "ds"
    (ds / "retarget").mkdir(parents=True)
    (ds / "manifest.json").write_text('{"handpipe_manifest": 1, "runs": []}')
    pq.write_table(t, ds / "retarget" / "myhand.parquet")
    code, _, err = run_cli("fit", "synergies", "--in", str(ds), "--table", "retarget/myhand", "--no-weights")
    assert code == 0, err
    r = io.read_table(ds / "synergies" / "retarget-myhand" / "synergy_ranges.parquet")
    assert r["alpha_min_limits"].notna().all()  # limits came from the recorded model file


def test_cli_group_by_a_column_with_nulls(run_cli, make_glove, tmp_path):
    # rows whose group key is null (e.g. the open-hand frames have no object) form their own group
    df = make_glove()
    df.loc[df.index[:40], "grasp"] = None
    csv = tmp_path / "angles.csv"
    df.to_csv(csv, index=False)
    code, out, err = run_cli("fit", "synergies", "--in", str(csv), "--joints", ",".join(J24), "--group-by", "grasp",
                             "--components", "2", "--out", str(tmp_path / "fit"))
    assert code == 0, err
    w = io.read_table(tmp_path / "fit" / "synergy_weights.parquet")
    assert len(w) == len(FAMILIES) + 1 and w["grasp"].isna().sum() == 1


def test_cli_trajectory_size_is_refused_before_allocating(run_cli, write_dataset, tmp_path):
    """--rate 1e4 with 3600 s phases once tried to allocate 64 GiB (a traceback); now a one-line error naming the flags."""
    ds = write_dataset(tmp_path)
    code, out, err = run_cli("fit", "synergies", "--in", str(ds), "--rate", "1e4", "--t-open", "3600", "--t-close", "3600")
    assert code == 1 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "72,000,001 samples per trajectory" in err and "at most 100,000" in err and "--rate" in err and "--t-open" in err, err
    assert not (ds / "synergies").exists()
    with pytest.raises(HandpipeError, match="samples per trajectory"):
        reach_to_grasp(Synergies(n_components=2).fit(np.random.default_rng(0).normal(size=(20, 3)), ["a", "b", "c"]),
                       np.zeros((1, 2)), np.zeros(2), 3600, 3600, 1e4)


@pytest.mark.parametrize("cmd", ["synergies", "shm"])
def test_cli_fits_refuse_unreachable_angles(run_cli, make_glove, write_dataset, tmp_path, cmd):
    """A finite 1e308 in a glove table (an old dataset, a table written by hand) used to give a traceback in fit shm
    and an internal schema error in fit synergies; now one line naming the table, the joint and the row."""
    df = make_glove(n_subjects=2, frames=40)
    df.loc[17, "index_mcp_fe"] = 1e308
    ds = write_dataset(tmp_path, df)
    code, out, err = run_cli("fit", cmd, "--in", str(ds))
    assert code == 1 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert f"{ds / 'glove'}: row 17" in err and "index_mcp_fe" in err and "1e+308" in err and ".handpipe" not in err, err


def test_cli_too_few_rows_for_the_components(run_cli, make_glove, write_dataset, tmp_path):
    """3 frames used to give 24-joint synergies with a 3rd component at 0.0 %, and --group-by grasp -k 5 on 5 rows a
    5th at 0.0 %: now an error naming the counts; fewer rows than joints is a warning (rank-deficient PCA)."""
    df = make_glove(n_subjects=1, frames=40)
    ds = write_dataset(tmp_path, df.iloc[:3].copy())
    code, out, err = run_cli("fit", "synergies", "--in", str(ds))
    assert code == 1 and "--components=3" in err and "found 3 rows of C" in err and len(err.strip().splitlines()) == 1, err
    five = df.groupby("grasp").head(1).iloc[:3].copy()
    five = pd.concat([five, five.iloc[:2]], ignore_index=True)
    five["grasp"] = list("abcde")
    ds5 = write_dataset(tmp_path / "g5", five)
    code, out, err = run_cli("fit", "synergies", "--in", str(ds5), "--group-by", "grasp", "-k", "5")
    assert code == 1 and "--components=5" in err and "found 5 rows of C (groups of grasp)" in err, err
    code, out, err = run_cli("fit", "synergies", "--in", str(ds5), "--group-by", "grasp", "-k", "2", "--name", "k2")
    assert code == 0 and "warning:" in err and "5 rows of C (groups of grasp) for 24 joints" in err and "rank-deficient" in err, err
    const = df.copy()
    const[list(HUMAN24_JOINTS)] = 0.3
    code, out, err = run_cli("fit", "synergies", "--in", str(write_dataset(tmp_path / "c", const)))
    assert code == 1 and "every joint constant" in err, err


def test_cli_fit_errors_name_the_dataset_table_not_the_snapshot(run_cli, tmp_path, monkeypatch):
    """An ingested dataset's glove/ is read through its pinned snapshot: messages used to name
    DS/.handpipe/objects/<run>/glove; an empty folder said 'expected Parquet files (or a .csv), found none'."""
    from datetime import datetime

    from handpipe.pipeline.errors import dataset_paths
    from handpipe.stages.glove import formats as F

    slots = np.zeros((50, 23))
    slots[:, :22] = 0.1 * np.sin(np.linspace(0, 3, 50))[:, None] * np.linspace(0.2, 1, 22)
    F.write_graspdb(tmp_path / "01_ex01-rad-001-grasp-su01.txt", slots, np.arange(50) * 0.016, datetime(2014, 11, 28, 8, 0, 0))
    monkeypatch.chdir(tmp_path)
    code, out, err = run_cli("ingest", "glove", "01_ex01-rad-001-grasp-su01.txt", "--out", "dsfit")
    assert code == 0, err
    assert list((tmp_path / "dsfit" / ".handpipe" / "objects").iterdir())   # read through the snapshot store
    for cmd in ("synergies", "shm"):
        code, out, err = run_cli("fit", cmd, "--in", "dsfit", "--where", "nocol=1")
        assert code == 1 and "dsfit/glove: expected column(s) nocol" in err and ".handpipe" not in err, err
    assert dataset_paths(f"{tmp_path}/dsfit/.handpipe/objects/2026-78aa3c5d/glove/subject=S1/p.parquet: bad") == \
        "dsfit/glove/subject=S1/p.parquet: bad"
    (tmp_path / "empty").mkdir()
    code, out, err = run_cli("fit", "synergies", "--in", "empty")
    assert code == 1 and "expected a dataset" in err and "glove/" in err and "Parquet files (or a .csv), found none" not in err, err
