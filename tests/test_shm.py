"""Joint ranking and simplified hand models: exact moment maths, paper rules, cross-validation, apply, CLI."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from handpipe.pipeline import io
from handpipe.schemas import HUMAN24_JOINTS
from handpipe.stages.ranking import joint_importance, n_components_for, rank_joints, ranked_order
from handpipe.stages.shm import MANDATORY, TABLE_III, Chunk, GroupedMoments, SimplifiedHandModels, apply_model, linear_map, sse_from_moments
from handpipe.stages.synergies import Moments

J24 = list(HUMAN24_JOINTS)
FAMILIES = ("circular_power", "prismatic_precision", "prismatic_power")  # the grasps of the make_glove fixture

def _human24():
    from handpipe.stages.handmodel import load_hand
    return load_hand("human24")


def _fit(df, **kw):
    kw.setdefault("hand", _human24())
    return SimplifiedHandModels(J24, **kw).fit(df[J24].to_numpy(), subject=df["subject"].to_numpy(),
                                                 trial=df["trial"].to_numpy(), family=df["grasp"].to_numpy())


def test_linear_map_and_exact_sse_match_direct_least_squares():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(800, 6)) @ rng.normal(size=(6, 6)) + 1.0
    tr, te = X[:500], X[500:]
    I, D = np.array([0, 3]), np.array([1, 2, 4, 5])
    A, b = linear_map(Moments.of(tr), I, D)
    coef, *_ = np.linalg.lstsq(np.c_[tr[:, I], np.ones(len(tr))], tr[:, D], rcond=None)
    np.testing.assert_allclose(A, coef[:2].T, atol=1e-10)
    np.testing.assert_allclose(b, coef[2], atol=1e-10)
    direct = ((te[:, D] - te[:, I] @ A.T - b) ** 2).sum()
    assert np.isclose(sse_from_moments(Moments.of(te), I, D, A, b), direct, rtol=1e-10)


def test_ranking_methods():
    rng = np.random.default_rng(1)
    # joint 0 drives a big component, joint 3 is constant, joint 4 is independent small noise
    z = rng.normal(size=(2000, 1))
    X = np.c_[2 * z, z + 0.05 * rng.normal(size=(2000, 1)), -z, np.zeros((2000, 1)), 0.01 * rng.normal(size=(2000, 1))]
    cov = np.cov(X, rowvar=False)
    imp, m = joint_importance(cov, n_components=1, method="cobos")
    assert m == 1 and imp[3] == 0 and imp[4] < 0.1 and imp[0] > 0.99
    h, _ = joint_importance(cov, n_components=1, method="communality")
    assert np.all((h >= -1e-12) & (h <= 1 + 1e-12))
    t = rank_joints(cov, list("abcde"), n_components=2)
    assert set(t["method"]) == {"cobos", "communality", "loading"}
    assert t[t["method"] == "loading"].sort_values("rank")["joint"].iloc[0] == "a"  # largest range
    ev = np.linalg.eigvalsh(cov)[::-1]
    assert n_components_for(ev, variance_threshold=0.5) == 1
    assert n_components_for(ev, n_components=5) == 5


def test_shm_paper_rules_exact_full_model_and_cv_growth(make_glove):
    df = make_glove(n_subjects=4, noise=0.02)
    m = _fit(df)
    t = m.table_
    assert m.cv_.startswith("leave-one-subject-out (4 folds)")
    full = t[(t["model"] == "k24")]
    assert (full["rms_joint_error"] == 0).all() and (full["max_joint_error"] == 0).all()
    assert np.allclose(full["rms_fingertip_error"], 0) and (full["n_fingertip_frames"] > 0).all()
    # the paper's rules: thumb and index abd/add and index PIP in every model of >= 3 DoF
    for model in m.models_:
        if model.k >= 3:
            assert set(MANDATORY) <= set(model.independent), model.name
    allr = t[(t["scope"] == "all") & t["model"].str.match(r"^k\d+$")].sort_values("k")
    e = allr["rms_joint_error"].to_numpy()
    tip = allr["rms_fingertip_error"].to_numpy()
    # held-out errors grow as k shrinks (nested models; tiny tolerance for CV noise)
    assert np.all(np.diff(e[2:]) <= 1e-3), e
    assert e[0] > 5 * e[-5] and tip[0] > tip[-5] > 0
    # presets of Table III are there, with their joints
    shm9 = t[(t["model"] == "SHM9") & (t["scope"] == "all")].iloc[0]
    assert shm9["independent"].split(",") == list(TABLE_III["SHM9"]) and shm9["k"] == 9
    assert set(t["scope"]) == {"all", *FAMILIES}
    # per-family frame counts add up
    fam = t[(t["model"] == "k5") & (t["scope"] != "all")]
    assert fam["n_frames"].sum() == len(df)


def test_cv_errors_are_held_out(make_glove):
    """Fold errors are measured on the held-out subject with maps fit on the others: recompute one by hand."""
    df = make_glove(n_subjects=3, noise=0.02, seed=3)
    m = _fit(df, presets=False, rules=False, max_fingertip_frames=0)
    model = next(x for x in m.models_ if x.k == 4)
    I = np.array([J24.index(j) for j in model.independent])
    D = np.array([i for i in range(24) if i not in I])
    sse = 0.0
    for s in sorted(df["subject"].unique()):
        tr, te = df[df["subject"] != s][J24].to_numpy(), df[df["subject"] == s][J24].to_numpy()
        coef, *_ = np.linalg.lstsq(np.c_[tr[:, I], np.ones(len(tr))], tr[:, D], rcond=None)
        sse += ((te[:, D] - np.c_[te[:, I], np.ones(len(te))] @ coef) ** 2).sum()
    row = m.table_[(m.table_["model"] == "k4") & (m.table_["scope"] == "all")].iloc[0]
    assert np.isclose(row["rms_joint_error"], np.sqrt(sse / (len(df) * 24)), rtol=1e-9)
    # in-sample errors are smaller than held-out ones
    ins = _fit(df, presets=False, rules=False, cv="none", max_fingertip_frames=0).table_
    assert ins[(ins["model"] == "k4") & (ins["scope"] == "all")]["rms_joint_error"].iloc[0] < row["rms_joint_error"]


def test_streamed_fit_equals_in_memory_and_single_subject_split(make_glove):
    df = make_glove(n_subjects=3, seed=4)
    X = df[J24].to_numpy()
    ref = _fit(df, max_fingertip_frames=0)
    gm = GroupedMoments(24, len(df))
    chunks = [Chunk(X[a:b], df["subject"].to_numpy()[a:b], df["trial"].to_numpy()[a:b], df["grasp"].to_numpy()[a:b], a)
              for a, b in zip(range(0, len(df), 333), list(range(333, len(df), 333)) + [len(df)])]
    for c in chunks:
        gm.update(c)
    s = SimplifiedHandModels(J24, max_fingertip_frames=0).fit_grouped(gm).evaluate(lambda: iter(chunks))
    num = ["rms_joint_error", "max_joint_error"]
    np.testing.assert_allclose(s.table_[num].to_numpy(), ref.table_[num].to_numpy(), rtol=1e-8, atol=1e-12)
    one = df[df["subject"] == "S01"]
    assert _fit(one, max_fingertip_frames=0).cv_.startswith("leave-one-trial-out")
    blk = SimplifiedHandModels(J24, max_fingertip_frames=0).fit(one[J24].to_numpy())
    assert blk.cv_.startswith("5 contiguous blocks")


def test_rules_and_apply_roundtrip(make_glove):
    df = make_glove(n_subjects=2, seed=5)
    m = _fit(df, max_fingertip_frames=0)
    cons = m.constraints_
    r = cons[(cons["model"] == "rules12") & (cons["joint"] == "middle_dip") & (cons["term"] != "offset")]
    assert list(r["term"]) == ["index_pip"] and np.isclose(r["coefficient"].iloc[0], 2 / 3)
    # apply a fitted model: independent joints untouched, dependents = A q_I + b
    rec, dep = apply_model(cons, "SHM9", df)
    model = next(x for x in m.models_ if x.name == "SHM9")
    A, b = m.maps_["SHM9"]
    np.testing.assert_array_equal(rec[model.independent].to_numpy(), df[model.independent].to_numpy())
    np.testing.assert_allclose(rec[dep].to_numpy(), df[model.independent].to_numpy() @ A.T + b, atol=1e-12)
    # all joints independent: exact reconstruction
    rec24, dep24 = apply_model(cons, "k24", df)
    assert dep24 == [] and np.array_equal(rec24[J24].to_numpy(), df[J24].to_numpy())
    # a hand built by the rules is reconstructed exactly by the rules model
    q = df[J24].copy()
    for f, src in (("index", "index"), ("middle", "index"), ("ring", "ring"), ("little", "ring")):
        for p in ("cmc", "mcp_aa", "mcp_fe", "pip"):
            q[f"{f}_{p}"] = q[f"{src}_{p}"]
        q[f"{f}_dip"] = 2 / 3 * q[f"{src}_pip"]
    rr, _ = apply_model(cons, "rules12", q)
    np.testing.assert_allclose(rr[J24].to_numpy(), q.to_numpy(), atol=1e-12)
    with pytest.raises(Exception, match="SHM99"):
        apply_model(cons, "SHM99", df)


def test_greedy_selection_not_worse_in_sample_than_ranking_selection(make_glove):
    df = make_glove(n_subjects=2, seed=6)
    kw = dict(cv="none", max_fingertip_frames=0, presets=False, rules=False)
    rank = _fit(df, selection="ranking", **kw)
    greedy = _fit(df, selection="greedy", **kw)
    # ranking selection: the mandatory joints, then the joints in the order of the joint ranking
    order = [j for j in ranked_order(rank.ranking_, rank.rank_method) if j not in MANDATORY]
    assert rank.order_ == list(MANDATORY) + order
    assert greedy.order_[:3] == list(MANDATORY) and greedy.order_ != rank.order_  # two different selections
    ea = rank.table_[rank.table_["scope"] == "all"].set_index("k")["rms_joint_error"]
    eb = greedy.table_[greedy.table_["scope"] == "all"].set_index("k")["rms_joint_error"]
    # greedy forward selection picks the least in-sample error at each k given the joints before it, so
    # past the shared mandatory joints it is never worse, and here strictly better for some k
    assert (eb.loc[4:] <= ea.loc[4:] + 1e-12).all()
    assert (eb.loc[4:23] < ea.loc[4:23] - 1e-6).any()
    assert np.allclose(eb.loc[:3], ea.loc[:3]) and eb.loc[24] == pytest.approx(ea.loc[24], abs=1e-12)


def test_cli_fit_shm_and_apply(run_cli, write_dataset, tmp_path):
    ds = write_dataset(tmp_path)
    code, out, err = run_cli("fit", "shm", "--in", str(ds), "--fingertip-frames", "500")
    assert code == 0, err
    assert "leave-one-subject-out" in out and "SHM9" in out
    base = ds / "synergies" / "glove"
    rk = io.read_table(base / "joint_ranking.parquet")
    assert len(rk) == 3 * 24 and (rk["n_components"] == 5).all()
    shm = io.read_table(base / "shm.parquet")
    assert {"k1", "k24", "SHM9", "SHM14", "rules12", "rules20"} <= set(shm["model"])
    assert shm["rms_fingertip_error"].notna().all()
    cons = io.read_table(base / "shm_constraints.parquet")
    assert set(cons["kind"]) == {"independent", "linear", "rule"}
    code, out, err = run_cli("fit", "shm", "--in", str(ds), "--apply", "SHM9", "--out", str(tmp_path / "rec.parquet"))
    assert code == 0, err
    rec = io.read_table(tmp_path / "rec.parquet")
    src = io.read_table(ds / "glove")
    np.testing.assert_array_equal(rec["index_pip"].to_numpy(), src["index_pip"].to_numpy())
    assert "middle_mcp_fe" in rec["estimated"].iloc[0] and "index_pip" not in rec["estimated"].iloc[0]
    code, out, err = run_cli("fit", "shm", "--in", str(ds), "--apply", "SHM99", "--out", str(tmp_path / "x.parquet"))
    assert code == 1 and "SHM99" in err and not (tmp_path / "x.parquet").exists()
    code, out, err = run_cli("fit", "shm", "--in", str(ds), "--cv", "sideways")
    assert code == 1 and "--cv" in err


WH_DOF = ("T_Rot T_MCP T_IP T_ABD I_MCP I_PIP I_DIP I_ABD M_MCP M_PIP M_DIP M_ABD R_MCP R_PIP R_DIP R_ABD "
          "L_MCP L_PIP L_DIP L_ABD PA W_Pitch W_Yaw").split()


def test_west_hogan_through_the_cli(run_cli, shared_data, tmp_path):
    """Real glove data, 7 subjects: the CLI reproduces the published VAF and gives held-out SHM errors."""
    import scipy.io as sio

    d = shared_data / "west-hogan-synergies"
    if not (d / "X_R2G_bySubject.mat").exists():
        pytest.skip("West & Hogan data not present")
    X = sio.loadmat(d / "X_R2G_bySubject.mat")["X_R2G_bySubject"]
    VAF = sio.loadmat(d / "VAF_R2G_bySubject.mat")["VAF_R2G_bySubject"]
    parts = []
    for s in range(X.shape[2]):
        p = pd.DataFrame(X[:, :, s], columns=WH_DOF)
        p.insert(0, "subject", f"S{s + 1}")
        parts.append(p)
    table = tmp_path / "r2g.csv"
    pd.concat(parts).to_csv(table, index=False)
    one = tmp_path / "s3.parquet"
    parts[2].to_parquet(one)
    code, _, err = run_cli("fit", "synergies", "--in", str(one), "--joints", ",".join(WH_DOF), "--out", str(tmp_path / "f3"))
    assert code == 0, err
    syn = io.read_table(tmp_path / "f3" / "synergies.parquet")
    evr = syn.groupby("component")["explained_variance_ratio"].first().to_numpy()
    np.testing.assert_allclose(evr, VAF[:, 2], atol=1e-4)
    code, out, err = run_cli("fit", "shm", "--in", str(table), "--joints", ",".join(WH_DOF), "--out", str(tmp_path / "shm"))
    assert code == 0, err
    t = io.read_table(tmp_path / "shm" / "shm.parquet")
    assert (t["cv"] == "leave-one-subject-out (7 folds)").all()
    e = t[t["scope"] == "all"].sort_values("k")["rms_joint_error"].to_numpy()
    assert len(e) == 23 and e[-1] == 0 and np.all(np.diff(e) <= 1e-9)  # greedy models: held-out error falls with k
    assert np.degrees(e[8]) < 8  # 9 of the 23 DoF reconstruct the hand within 8° RMS on unseen subjects (measured 6.1°)


def test_many_trials_use_grouped_folds(make_glove):
    df = make_glove(n_subjects=1, trials_per_grasp=8, frames=40, seed=9)  # 24 trials, one subject
    m = _fit(df, max_fingertip_frames=0, presets=False, rules=False)
    assert m.cv_.startswith("20-fold by trial") and m.n_folds_ == 20
    t = m.table_
    assert t[(t["model"] == "k24")]["rms_joint_error"].eq(0).all()


def test_intended_for_only_for_human24(make_glove):
    df = make_glove(n_subjects=2, seed=10)
    t = _fit(df, max_fingertip_frames=0).table_
    assert t.loc[t["k"] == 2, "intended_for"].eq("circular_power").all()
    assert t.loc[t["k"] == 10, "intended_for"].str.contains("circular_precision").all()
    sub = SimplifiedHandModels(J24[:8]).fit(df[J24[:8]].to_numpy(), subject=df["subject"].to_numpy())
    assert sub.table_["intended_for"].str.startswith("n/a").all()
    assert not any(m.selection in ("cobos_table_iii", "rules") for m in sub.models_)


def test_cli_fit_shm_checks_its_options_and_rows(run_cli, make_glove, write_dataset, tmp_path):
    """--rank-method bogus (exit 0, an empty ranking), --family-column nocol (silently ignored), --rank-components 100
    (clipped), and 3 rows (24-DoF models cross-validated) used to pass: now one-line errors naming the flag / counts."""
    ds = write_dataset(tmp_path, make_glove(n_subjects=2, frames=30))
    for args, want in ((["--rank-method", "bogus"], "--rank-method='bogus': expected one of cobos, communality, loading"),
                       (["--family-column", "nocol"], "--family-column=nocol: expected a column of"),
                       (["--rank-components", "100"], "--rank-components=100: expected at most 24 (the number of joints)")):
        code, out, err = run_cli("fit", "shm", "--in", str(ds), *args)
        assert code == 1 and want in err and len(err.strip().splitlines()) == 1 and ".handpipe" not in err, (args, err)
    code, out, err = run_cli("fit", "shm", "--in", str(ds), "--family-column", "nocol")
    assert "grasp" in err and "subject" in err   # the table's columns
    assert not (ds / "synergies").exists()
    small = write_dataset(tmp_path / "s", make_glove(n_subjects=1, frames=30).iloc[:3].copy())
    code, out, err = run_cli("fit", "shm", "--in", str(small))
    assert code == 1 and "expected at least 6 usable rows" in err and "--rank-components=5" in err and "found 3" in err, err
    few = write_dataset(tmp_path / "f", make_glove(n_subjects=1, frames=20).iloc[:20].copy())
    code, out, err = run_cli("fit", "shm", "--in", str(few), "--cv", "none")
    assert code == 0 and "warning:" in err and "20 usable rows for 24 joints" in err, err
