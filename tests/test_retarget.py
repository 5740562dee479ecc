"""Retargeting round trips: random in-limit poses → FK fingertips → IK → fingertip residual (fixed seeds)."""
from __future__ import annotations

import numpy as np
import pytest

from handpipe.stages.handmodel import list_hands, load_hand
from handpipe.stages.retarget import joint_map, sequence_positions, solve_ik, solve_sequence

N = 400


def _check(r, label):
    med, p99 = np.median(r.residual), np.percentile(r.residual, 99)
    assert med < 1e-4, f"{label}: median residual {med * 1e3:.4f} mm"
    assert p99 < 1e-3, f"{label}: p99 residual {p99 * 1e3:.4f} mm"
    assert r.reached.mean() >= 0.99, label


@pytest.mark.parametrize("name", [h for h in list_hands()])
def test_round_trip_every_shipped_model(name):
    h = load_hand(name)
    q = h.random_q(N, 7)
    tips = h.fingertips(q)
    r = solve_ik(h, tips, h.fingers)
    _check(r, name)
    assert np.all(r.q >= h.lower - 1e-12) and np.all(r.q <= h.upper + 1e-12), "joint limits honoured"
    np.testing.assert_allclose(h.fingertips(r.q), tips, atol=1e-3)


def test_non_redundant_fingers_recover_the_joints():
    # DEXMART fingers: 3 variables for a 3-D fingertip → the joints themselves come back
    h = load_hand("dexmart")
    q = h.random_q(N, 3, margin=0.05)
    r = solve_ik(h, h.fingertips(q), h.fingers)
    err = np.abs(r.q - q)
    assert np.median(err) < 1e-5 and np.percentile(err, 95) < 1e-3


def test_coupled_joints_stay_coupled():
    h = load_hand("dexmart")
    q = h.random_q(100, 4)
    r = solve_ik(h, h.fingertips(q), h.fingers)
    cj = h.chain_joints(r.q)
    for f in h.fingers:
        np.testing.assert_array_equal(cj[f"{f}_dist"], cj[f"{f}_med"])
    # single-motor modular hand: every joint equals the motor
    m = load_hand("modular3")
    qm = m.random_q(50, 1)
    rm = solve_ik(m, m.fingertips(qm), m.fingers)
    np.testing.assert_allclose(rm.q, qm, atol=1e-4)


def test_unreachable_target_flagged_and_closest_pose():
    h = load_hand("dexmart")
    q = h.random_q(20, 5)
    tips = h.fingertips(q)
    far = tips.copy()
    far[:10, 1] += np.array([0.5, 0.0, 0.0])  # 50 cm away from the index finger's workspace
    r = solve_ik(h, far, h.fingers)
    assert not r.reached[:10].any() and r.reached[10:].all()
    assert np.all(r.residual[:10] > 0.2)
    # the other fingers are still solved exactly
    assert np.all(np.delete(r.finger_err[:10], 1, axis=1) < 1e-4)
    # closest pose: no sampled in-limit configuration gets the index tip closer than the solver did
    qs = h.random_q(20000, 9)
    best = np.min(np.linalg.norm(h.fingertips(qs)[:, 1][None] - far[:10, 1][:, None], axis=2), axis=1)
    assert np.all(r.finger_err[:10, 1] <= best + 1e-6)


def test_clik_jacobian_transpose_converges():
    h = load_hand("dexmart")
    q = h.random_q(40, 8)
    r = solve_ik(h, h.fingertips(q), h.fingers, method="clik")
    assert np.median(r.residual) < 1e-4 and np.percentile(r.residual, 95) < 1e-3


def _smooth(h, n, seed):
    keys = h.random_q(6, seed, margin=0.1)
    s = np.linspace(0, 5, n)
    i0 = np.minimum(np.floor(s).astype(int), 4)
    w = (s - i0)[:, None]
    return keys[i0] * (1 - w) + keys[i0 + 1] * w


def test_sequence_warm_start_smooth_trajectory():
    h = load_hand("human24")
    q = _smooth(h, 600, 2)
    seq = np.repeat([0, 1], 300)
    r = solve_sequence(h, h.fingertips(q), h.fingers, seq)
    assert np.median(r.residual) < 1e-4 and r.residual.max() < 1e-3
    # warm-started frames need fewer iterations than the same frames solved independently
    cold = solve_ik(h, h.fingertips(q), h.fingers)
    assert r.iterations.mean() < cold.iterations.mean()
    # non-redundant fingers: the joint trajectory itself comes back, continuous
    d = load_hand("dexmart")
    qd = _smooth(d, 500, 3)
    rd = solve_sequence(d, d.fingertips(qd), d.fingers, np.zeros(500))
    err = np.abs(rd.q - qd)
    assert np.median(err) < 1e-5 and np.percentile(err, 99) < 1e-3 and err.max() < 0.05  # near-singular poses: 1 µm ↔ 10 mrad


def test_subset_of_fingers_and_sequence_positions():
    h = load_hand("human24")
    q = h.random_q(50, 1)
    tips = h.fingertips(q)[:, [0, 1]]
    r = solve_ik(h, tips, ["thumb", "index"])
    assert r.finger_err.shape == (50, 2) and np.median(r.residual) < 1e-4
    # untargeted fingers keep their start (middle of the ranges)
    mid = h.joint_names.index("ring_pip")
    np.testing.assert_allclose(r.q[:, mid], h.mid()[mid])
    np.testing.assert_array_equal(sequence_positions(np.array([3, 3, 3, 1, 1, 4])), [0, 1, 2, 0, 1, 0])


def test_joint_map_linear_and_clipped():
    h = load_hand("dexmart")
    src = ["a", "b"]
    qh = np.array([[0.1, 0.2], [3.0, -1.0]])
    q = joint_map(qh, src, {"index_prox": {"terms": {"a": 1.0}}, "index_med": {"terms": {"a": 0.5, "b": 1.0}, "offset": 0.1}}, h)
    i, m = h.joint_names.index("index_prox"), h.joint_names.index("index_med")
    assert q[0, i] == pytest.approx(0.1) and q[0, m] == pytest.approx(0.05 + 0.2 + 0.1)
    assert q[1, i] == pytest.approx(h.upper[i]) and q[1, m] == pytest.approx(0.6)


# --------------------------------------------------------------------------- CLI
import pandas as pd  # noqa: E402

from handpipe.pipeline import io  # noqa: E402
from handpipe.schemas import HUMAN24_JOINTS  # noqa: E402


def _tips_csv(path, hand, q, subjects=("S1",)):
    t = hand.fingertips(q)
    n = len(q)
    d = {"subject": np.repeat(subjects, int(np.ceil(n / len(subjects))))[:n], "sample": np.arange(n),
         "trial": ["t1"] * n, "frame": np.arange(n)}
    for i, f in enumerate(hand.fingers):
        for k, a in enumerate("xyz"):
            d[f"{f}_tip_{a}"] = t[:, i, k]
    pd.DataFrame(d).to_csv(path, index=False)
    return t


def test_cli_fit_retarget_fingertips_csv(run_cli, tmp_path):
    h = load_hand("dexmart")
    q = _smooth(h, 120, 5)
    csv = tmp_path / "tips.csv"
    _tips_csv(csv, h, q)
    ds = tmp_path / "ds"
    code, out, err = run_cli("fit", "retarget", "--fingertips", str(csv), "--robot", "dexmart", "--out", str(ds),
                             "--align", "none", "--no-scale")
    assert code == 0, err
    df = io.read_table(ds / "retarget" / "dexmart.parquet")
    assert len(df) == 120 and list(h.joint_names) == [c for c in df.columns if c in h.joint_names]
    assert df["reached"].all() and df["residual_m"].median() < 1e-4
    jerr = np.abs(df[list(h.joint_names)].to_numpy() - q)
    assert np.median(jerr) < 1e-5 and jerr.max() < 0.02  # non-redundant: the joints come back
    assert df["index_sigma1"].between(0, 1).all() and (df["index_sigma2"] > 0).all()
    meta = io.table_metadata(ds / "retarget" / "dexmart.parquet")
    assert meta["extra"]["robot"] == "dexmart" and meta["schema"]["units"]["residual_m"] == "m"
    # unchanged inputs: skipped
    code, out, err = run_cli("fit", "retarget", "--fingertips", str(csv), "--robot", "dexmart", "--out", str(ds),
                             "--align", "none", "--no-scale")
    assert code == 0 and "skipped" in err


def test_cli_bad_fingertips_one_line_error_no_output(run_cli, tmp_path):
    csv = tmp_path / "tips.csv"
    pd.DataFrame({"subject": ["S1"], "sample": [0], "index_tip_x": ["abc"], "index_tip_y": [0.1], "index_tip_z": [0.0]}).to_csv(csv, index=False)
    ds = tmp_path / "ds"
    code, out, err = run_cli("fit", "retarget", "--fingertips", str(csv), "--robot", "dexmart", "--out", str(ds))
    assert code == 1 and "index_tip_x" in err and "tips.csv:2" in err
    assert not (ds / "retarget").exists()
    pd.DataFrame({"subject": ["S1"], "index_tip_x": [0.1]}).to_csv(csv, index=False)
    code, out, err = run_cli("fit", "retarget", "--fingertips", str(csv), "--robot", "dexmart", "--out", str(ds))
    assert code == 1 and "'sample'" in err


def test_cli_glove_path_human24_onto_itself_and_joint_map(glove_rows, run_cli, tmp_path):
    h = load_hand("human24")
    q = _smooth(h, 150, 6)
    ds = tmp_path / "ds"
    io.write_table(ds / "glove", glove_rows(q), "glove")
    code, out, err = run_cli("fit", "retarget", "--in", str(ds), "--robot", "human24")
    assert code == 0, err
    df = io.read_table(ds / "retarget" / "human24.parquet")
    assert df["reached"].all() and df["residual_m"].max() < 1e-3
    # fingertips of the solution equal the glove fingertips (redundant fingers: joints may differ)
    np.testing.assert_allclose(h.fingertips(df[list(h.joint_names)].to_numpy()), h.fingertips(q), atol=1e-3)
    assert df["sample"].tolist() == list(range(150))
    # the DEXMART paper's joint-to-joint baseline, with its (larger) fingertip error reported
    code, out, err = run_cli("fit", "retarget", "--in", str(ds), "--robot", "dexmart", "--method", "joint-map")
    assert code == 0, err
    jm = io.read_table(ds / "retarget" / "dexmart.parquet")
    i = HUMAN24_JOINTS.index("index_pip")
    d = load_hand("dexmart")
    np.testing.assert_allclose(jm["index_med"], np.clip(q[:, i], d.lower[d.joint_names.index("index_med")], d.upper[d.joint_names.index("index_med")]))
    assert (jm["iterations"] == 0).all() and jm["residual_m"].notna().all()
    # DLS on the same glove data beats the joint map on fingertip error
    code, out, err = run_cli("fit", "retarget", "--in", str(ds), "--robot", "dexmart", "--force")
    assert code == 0, err
    dl = io.read_table(ds / "retarget" / "dexmart.parquet")
    assert dl["residual_m"].median() < jm["residual_m"].median()


def test_cli_workspace_and_hands(run_cli, tmp_path):
    ds = tmp_path / "ds"
    code, out, err = run_cli("fit", "workspace", "--robot", "dexco", "--out", str(ds), "--samples", "500")
    assert code == 0, err
    ws = io.read_table(ds / "workspace" / "dexco.parquet")
    assert len(ws) == 1000 and set(ws["finger"]) == {"thumb", "index"}
    assert ws["sigma1"].between(0, 1).all() and (ws["sigma2"] >= 0).all()
    code, out, err = run_cli("hands", "list")
    assert code == 0 and "dexmart" in out and "modular3" in out
    code, out, err = run_cli("hands", "show", "dexmart")
    assert code == 0 and "index_med" in out and "check: ok" in out
    code, out, err = run_cli("hands", "show", "no_such")
    assert code == 1 and "unknown hand" in err


def test_workspace_streams_blocks_and_keeps_the_samples(run_cli, tmp_path, monkeypatch):
    """fit workspace writes block by block (one row group per block, memory of one block), the uniform samples are
    HandModel.random_q(n, seed) whatever the block size, rows ordered by finger then sample."""
    import pyarrow.parquet as pq

    from handpipe.stages import workspace

    h = load_hand("dexco")
    small = workspace.sample_workspace(h, 50, seed=3, chunk=7)
    big = workspace.sample_workspace(h, 50, seed=3, chunk=1000)
    pd.testing.assert_frame_equal(small, big)
    q = h.random_q(50, 3)
    for f in h.fingers:
        d = small[small["finger"] == f]
        np.testing.assert_array_equal(d["sample"], np.arange(50))
        np.testing.assert_allclose(d[list(h.joint_names)].to_numpy(), q)
        np.testing.assert_allclose(d[["x", "y", "z"]].to_numpy(), h.fingertips(q)[:, list(h.fingers).index(f)], atol=1e-12)
    assert list(dict.fromkeys(small["finger"])) == list(h.fingers)
    monkeypatch.setattr(workspace, "CHUNK", 100)
    ds = tmp_path / "ds"
    code, out, err = run_cli("fit", "workspace", "--robot", "dexco", "--out", str(ds), "--samples", "1000")
    assert code == 0, err
    f = ds / "workspace" / "dexco.parquet"
    assert pq.ParquetFile(f).metadata.num_row_groups == 20   # 2 fingers x 10 blocks: streamed, never one DataFrame
    assert len(io.read_table(f)) == 2000
    # the range accepted is the one that works (streamed): 10^8 is refused by --samples, before anything runs
    code, out, err = run_cli("fit", "workspace", "--robot", "dexco", "--out", str(ds), "--samples", "100000000")
    assert code != 0 and "--samples" in err and len(err.strip().splitlines()) == 1


def test_workspace_grid_has_about_samples_points_per_finger(run_cli, tmp_path):
    from handpipe.schemas.errors import InputError
    from handpipe.stages import workspace

    h = load_hand("dexco")
    ds = tmp_path / "ds"
    code, out, err = run_cli("fit", "workspace", "--robot", "dexco", "--out", str(ds), "--samples", "10000", "--grid")
    assert code == 0, err
    ws = io.read_table(ds / "workspace" / "dexco.parquet")
    for f in h.fingers:
        d = ws[ws["finger"] == f]
        v = [h.joint_names[i] for i in h.chain(f).vars]
        assert len(d) == 10 ** len(v) == 10000                 # 10 points on each of the chain's 4 joints
        assert all(d[j].nunique() == 10 for j in v)
        others = [j for j in h.joint_names if j not in v]
        assert d[others].isna().all().all()                    # not part of this finger's grid
    # even 2 per joint is more than --samples: a warning naming the count
    code, out, err = run_cli("fit", "workspace", "--robot", "dexco", "--out", str(ds), "--samples", "3", "--grid")
    assert code == 0 and "even 2 points per joint give 16 samples" in err, err
    assert len(io.read_table(ds / "workspace" / "dexco.parquet")) == 32
    # a chain too long for any grid within the limit: refused before anything is computed
    with pytest.raises(InputError, match="even 2 points per joint make 16 samples, more than 10"):
        workspace.plan_workspace(h, 5, "grid", max_samples=10)


def test_workspace_notes_fingers_below_three_joints_and_refuses_bad_in(run_cli, tmp_path):
    ds = tmp_path / "ds"
    code, out, err = run_cli("fit", "workspace", "--robot", "modular3", "--out", str(ds), "--samples", "20")
    assert code == 0, err
    assert "sigma1 = sigma2 = 0 everywhere for fingers with fewer than 3 joints" in err and "thumb (1)" in err, err
    f = tmp_path / "manifest.json"
    f.write_text("{}")
    code, out, err = run_cli("fit", "workspace", "--robot", "dexco", "--in", str(f))
    line, = err.strip().splitlines()
    assert code == 1 and line.startswith(f"error: --in {f}: expected a dataset directory"), line
    assert f.read_text() == "{}"


def test_workspace_refuses_urdf_without_tip_links(run_cli, tmp_path, shared_data):
    ds = tmp_path / "ds"
    code, out, err = run_cli("fit", "workspace", "--robot", str(shared_data / "dex-urdf" / "barrett_hand" / "bhand_model.urdf"),
                             "--out", str(ds), "--samples", "10")
    assert code == 1, out + err
    line, = err.strip().splitlines()
    assert "moves no fingertip" in line and "fix:" in line, line
    assert not ds.exists()


def test_compliance_congruence_round_trip():
    from handpipe.stages import compliance as cp

    h = load_hand("dexco")
    J_a, joints, acts = cp.hand_actuation(h)
    rng = np.random.default_rng(0)
    A = rng.normal(size=(7, 7))
    K_a = A @ A.T + 7 * np.eye(7)
    C_a = np.linalg.inv(K_a)
    C_q = cp.joint_compliance_from_actuators(C_a, J_a)
    K_q = cp.joint_stiffness_from_actuators(K_a, J_a)
    np.testing.assert_allclose(C_q @ K_q, np.eye(7), atol=1e-9)          # C_q = K_q⁻¹
    np.testing.assert_allclose(cp.actuator_stiffness_from_joints(K_q, J_a), K_a, atol=1e-9)
    q = h.random_q(3, 1)
    Cf = cp.fingertip_compliance(h, q, C_a)
    J = h.jacobians(q)[:, 0][..., [h.joint_names.index(j) for j in joints]]
    np.testing.assert_allclose(Cf["thumb"], J @ C_q @ np.swapaxes(J, 1, 2), atol=1e-12)
    Kf = cp.cartesian_stiffness(K_q, J)
    np.testing.assert_allclose(Kf @ Cf["thumb"], np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-6)
    s1, s2 = cp.ellipsoid_indices(Cf["thumb"])
    assert np.all((s1 > 0) & (s1 <= 1)) and np.all(s2 > 0)


def test_missing_fingertips_are_skipped_not_fatal():
    h = load_hand("human24")
    q = h.random_q(30, 9)
    t = h.fingertips(q)
    t[:10, 1] = np.nan        # index marker lost in 10 frames
    t[20:, :] = np.nan        # nothing seen in the last 10 frames
    r = solve_ik(h, t, h.fingers)
    assert np.isnan(r.finger_err[:10, 1]).all() and (r.finger_err[:10, [0, 2, 3, 4]] < 1e-4).all()
    assert (r.residual[:20] < 1e-4).all() and np.isnan(r.residual[20:]).all() and not r.reached[20:].any()


def test_cli_finger_lengths_from_open_hand_frames(run_cli, tmp_path):
    base = load_hand("human24")
    want = {"thumb": 0.09, "index": 0.16, "middle": 0.17, "ring": 0.155, "little": 0.13}
    subj = base.scaled(want)
    q = np.vstack([np.zeros((3, 24)), _smooth(base, 60, 4)])
    t = subj.fingertips(q)
    d = {"subject": ["S9"] * len(q), "sample": np.arange(len(q)), "trial": ["t"] * len(q), "frame": np.arange(len(q)),
         "open_hand": [True] * 3 + [False] * 60}
    for i, f in enumerate(base.fingers):
        for k, a in enumerate("xyz"):
            d[f"{f}_tip_{a}"] = t[:, i, k]
    csv = tmp_path / "tips.csv"
    pd.DataFrame(d).to_csv(csv, index=False)
    code, out, err = run_cli("fit", "retarget", "--fingertips", str(csv), "--robot", "human24", "--out", str(tmp_path / "ds"))
    assert code == 0, err
    meta = io.table_metadata(tmp_path / "ds" / "retarget" / "human24.parquet")["extra"]
    for f, L in want.items():
        assert meta["scaled_lengths_m"]["S9"][f] == pytest.approx(L, rel=1e-9)
    df = io.read_table(tmp_path / "ds" / "retarget" / "human24.parquet")
    assert df["reached"].all() and df["residual_m"].median() < 1e-4


def test_per_finger_alignment_maps_open_hands_finger_by_finger():
    """--align-fingers: the reference's open fingers land exactly on the scaled robot's open fingers
    (bases, tips, and the curl direction), where the whole-hand rigid match leaves centimetres."""
    from handpipe.stages.retarget import finger_frame, subject_robot

    human, robot = load_hand("human24"), load_hand("dexmart")
    L = {"thumb": 0.12, "index": 0.17, "middle": 0.175, "ring": 0.165, "little": 0.14}
    fingers = list(robot.fingers)
    ref = human.scaled(L)
    open_ref = ref.fingertips(ref.zero()[None])[:, [ref.fingers.index(f) for f in fingers]]
    h, whole = subject_robot(robot, human, L, fingers)
    h2, per = subject_robot(robot, human, L, fingers, per_finger=True)
    open_rob = h.fingertips(h.zero()[None])
    err_whole = np.linalg.norm(whole.apply(open_ref, fingers) - open_rob, axis=-1)
    err_per = np.linalg.norm(per.apply(open_ref, fingers) - open_rob, axis=-1)
    assert err_per.max() < 1e-9 and err_whole.max() > 0.02, (err_per, err_whole)
    assert set(per.fingers) == set(fingers)
    for f in fingers:  # the reference finger's base and curl direction go to the robot's
        M, b_ref, b_rob = per.fingers[f]
        _, F_ref, l_ref = finger_frame(ref, f)
        _, F_rob, l_rob = finger_frame(h, f)
        assert np.allclose(M @ F_ref[:, 1] * l_ref / l_rob, F_rob[:, 1]) and np.allclose(b_rob, h.finger_bases()[f])
    # a hand onto itself: nothing to align, per finger or not
    _, same = subject_robot(human, human, None, list(human.fingers), per_finger=True)
    assert same.fingers == {} and np.allclose(same.R, np.eye(3))


def test_cli_align_fingers_retargets_the_human_open_hand_onto_dexmart_zero(run_cli, tmp_path):
    human = load_hand("human24")
    csv = tmp_path / "tips.csv"
    _tips_csv(csv, human, np.zeros((3, human.n_joints)))
    for flag, reached in (("--align-fingers", True), ("--align-hand", False)):
        ds = tmp_path / flag.strip("-")
        code, out, err = run_cli("fit", "retarget", "--fingertips", str(csv), "--robot", "dexmart", "--out", str(ds),
                                 "--no-scale", flag)
        assert code == 0, err
        df = io.read_table(ds / "retarget" / "dexmart.parquet")
        assert bool(df["reached"].all()) is reached, (flag, df["residual_m"].to_numpy())
        if reached:  # the open hand is the robot's zero pose
            assert np.abs(df[list(load_hand("dexmart").joint_names)].to_numpy()).max() < 1e-3
        assert io.table_metadata(ds / "retarget" / "dexmart.parquet")["extra"]["aligned_per_finger"] is reached


def test_dls_step_of_one_fingertip_matches_the_general_solve():
    """The 3 x 3 adjugate solve of a fingertip's DLS step against np.linalg.solve of the same system, for 3-6
    joints, damping from large to the solver's floor, and Jacobians near rank 2 (a straight finger)."""
    from handpipe.stages import ik

    rng = np.random.default_rng(7)
    for n in (3, 4, 5, 6):
        J = rng.normal(size=(300, 3, n)) * 0.05
        J[:100, 2] = J[:100, 1] * 0.5 + 1e-7 * rng.normal(size=(100, n))   # nearly rank 2
        e = rng.normal(size=(300, 3)) * 1e-3
        scale = np.einsum("ijk,ijk->i", J, J) / n
        Jt = np.swapaxes(J, 1, 2)
        for f in (1e-1, 1e-3, 1e-9):
            mu = f * scale
            want = (Jt @ np.linalg.solve(J @ Jt + mu[:, None, None] * np.eye(3), e[:, :, None]))[:, :, 0]
            got = ik._dls_step(J, e, mu)
            if f >= 1e-3:
                np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * np.abs(want).max())
            else:   # condition ~1e9: both answers carry rounding; compare how well each solves (JᵀJ + μI)Δq = Jᵀe
                M, rhs = Jt @ J + mu[:, None, None] * np.eye(n), (Jt @ e[:, :, None])[:, :, 0]

                r_got, r_want = (np.linalg.norm((M @ d[:, :, None])[:, :, 0] - rhs, axis=1).max() for d in (got, want))
                assert r_got < 50 * r_want
                np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-6 * np.abs(want).max())


@pytest.mark.parametrize("cmd", ["retarget", "workspace"])
def test_cli_robot_name_that_leaves_its_folder_is_refused(run_cli, repo, tmp_path, cmd):
    """A model file's name becomes retarget/<name>.parquet: a name with '/' or '..' is one line, nothing written."""
    import json

    d = json.loads((repo / "schemas" / "hands" / "modular3.json").read_text())
    d["name"] = "../../escape"
    model = tmp_path / "bad.json"
    model.write_text(json.dumps(d))
    ds = tmp_path / "ds"
    args = ("fit", "workspace", "--robot", str(model), "--out", str(ds)) if cmd == "workspace" else \
        ("fit", "retarget", "--robot", str(model), "--in", str(tmp_path), "--out", str(ds))
    code, out, err = run_cli(*args)
    assert code == 1, out + err
    line, = err.strip().splitlines()
    assert "--robot" in line and "'../../escape'" in line, line
    assert not ds.exists() and not (tmp_path.parent / "escape").exists()


# --------------------------------------------------------------------------- left robot hands (mirrored targets)
def _right_hand_urdf(path):
    """A four-finger right hand in the human hand frame's convention (fingers along +y, index → ring along +x,
    thumb on the −x side, the back of the hand +z): abduction then two flexion joints a finger, curling to −z."""
    fingers = {"thumb": ((-0.035, 0.02, -0.01), (-0.6, 0.8, -0.2)), "index": ((-0.02, 0.09, 0.0), (0, 1, 0)),
               "middle": ((0.0, 0.095, 0.0), (0, 1, 0)), "ring": ((0.02, 0.088, 0.0), (0, 1, 0))}
    xml = ['<?xml version="1.0"?>', '<robot name="toy_right">', '  <link name="palm"/>']
    for f, (b, d) in fingers.items():
        d = np.array(d, float) / np.linalg.norm(d)
        side = np.cross([0, 0, 1.0], d)  # flexion axis z × d: a positive angle curls the finger to −z
        side /= np.linalg.norm(side)
        seg = [0.04, 0.03, 0.025]
        xml += [f'  <link name="{f}_base"/><link name="{f}_prox"/><link name="{f}_dist"/><link name="{f}_tip"/>',
                f'  <joint name="{f}_abd" type="revolute"><parent link="palm"/><child link="{f}_base"/>'
                f'<origin xyz="{b[0]} {b[1]} {b[2]}"/><axis xyz="0 0 1"/><limit lower="-0.3" upper="0.3"/></joint>',
                f'  <joint name="{f}_mcp" type="revolute"><parent link="{f}_base"/><child link="{f}_prox"/>'
                f'<origin xyz="0 0 0"/><axis xyz="{side[0]} {side[1]} {side[2]}"/><limit lower="0" upper="1.5"/></joint>']
        for a, c, L in (("prox", "dist", seg[0]), ("dist", "tip", seg[1])):
            p = d * L
            kind = "revolute" if c == "dist" else "fixed"
            lim = '<limit lower="0" upper="1.5"/>' if kind == "revolute" else ""
            ax = f'<axis xyz="{side[0]} {side[1]} {side[2]}"/>' if kind == "revolute" else ""
            xml.append(f'  <joint name="{f}_{c}_j" type="{kind}"><parent link="{f}_{a}"/><child link="{f}_{c}"/>'
                       f'<origin xyz="{p[0]} {p[1]} {p[2]}"/>{ax}{lim}</joint>')
    path.write_text("\n".join(xml + ["</robot>", ""]))
    return path


def _mirror_urdf(src, dst, name):
    """The mirror image (x → −x) of the URDF at ``src``: every frame T becomes S·T·S (S = diag(−1, 1, 1): proper
    frames again), so an origin's xyz → S·xyz, its rotation → S·R·S, and a joint axis a → −S·a (a rotation by q about
    a, mirrored, is one by q about −S·a: the joint angles stay the same).  FK of the mirror = S·FK for any q."""
    import xml.etree.ElementTree as ET

    from scipy.spatial.transform import Rotation

    S = np.diag([-1.0, 1.0, 1.0])
    tree = ET.parse(src)
    root = tree.getroot()
    root.set("name", name)
    for j in root.iter("joint"):
        o = j.find("origin")
        if o is not None:
            xyz = np.array([float(v) for v in o.get("xyz", "0 0 0").split()])
            R = Rotation.from_euler("xyz", [float(v) for v in o.get("rpy", "0 0 0").split()]).as_matrix()
            o.set("xyz", " ".join(repr(float(v)) for v in S @ xyz))
            o.set("rpy", " ".join(repr(float(v)) for v in Rotation.from_matrix(S @ R @ S).as_euler("xyz")))
        a = j.find("axis")
        if a is not None and j.get("type") in ("revolute", "continuous"):
            a.set("xyz", " ".join(repr(float(v)) for v in -S @ np.array([float(v) for v in a.get("xyz").split()])))
        elif a is not None:  # prismatic: a translation along a, mirrored, is one along S·a
            a.set("xyz", " ".join(repr(float(v)) for v in S @ np.array([float(v) for v in a.get("xyz").split()])))
    tree.write(dst)
    return dst


def test_mirrored_urdf_is_the_mirror_image(tmp_path):
    right = load_hand(_right_hand_urdf(tmp_path / "toy_right.urdf"))
    left = load_hand(_mirror_urdf(tmp_path / "toy_right.urdf", tmp_path / "toy_left.urdf", "toy_left"))
    q = right.random_q(50, 3)
    np.testing.assert_allclose(left.fingertips(q), right.fingertips(q) * [-1, 1, 1], atol=1e-12)
    assert left.meta["tips"] == right.meta["tips"]


def _toy_pair(tmp_path):
    right = _right_hand_urdf(tmp_path / "toy_right.urdf")
    return load_hand(right), load_hand(_mirror_urdf(right, tmp_path / "toy_left.urdf", "toy_left"))


def test_chirality_left_robot_hands_only(tmp_path):
    from handpipe.stages.retarget import MIRROR_RATIO, chirality

    human = load_hand("human24")
    right, left = _toy_pair(tmp_path)
    c = chirality(human, left, list(left.fingers))
    assert c.mirrored and c.rms_mirrored < 0.6 * c.rms_proper, c
    assert not chirality(human, right, list(right.fingers)).mirrored
    c = chirality(right, left, list(left.fingers))   # exact mirror images: the mirrored directions fit exactly
    assert c.mirrored and c.rms_mirrored < 1e-12
    for name in list_hands():   # every shipped model is a right hand (or symmetric): unchanged
        h = load_hand(name)
        c = chirality(human, h, list(h.fingers))
        assert not c.mirrored and not c.rms_mirrored < MIRROR_RATIO * c.rms_proper, (name, c)


def _rt(robot, targets, fingers, reference, **kw):
    from handpipe.stages.retarget import retarget_frame

    n = len(targets)
    df = pd.DataFrame({"subject": ["S1"] * n, "sample": np.arange(n), "trial": ["t1"] * n, "frame": np.arange(n)})
    return retarget_frame(robot, df, fingers, targets, reference=reference, **kw)


def test_right_postures_retargeted_onto_the_mirrored_hand_come_back(tmp_path):
    # the reference is the right toy hand, the robot its mirror image: the mirrored targets are the left hand's
    # fingertips at the very same joint angles, so IK recovers them exactly
    right, left = _toy_pair(tmp_path)
    fingers = list(right.fingers)
    q = right.random_q(40, 11, margin=0.05)
    out = _rt(left, right.fingertips(q), fingers, right, smooth=False)
    assert out["residual_m"].max() < 1e-6
    np.testing.assert_allclose(out[list(left.joint_names)].to_numpy(), q, atol=1e-3)   # the tips are exact (above)
    for f in fingers:
        assert out[f"{f}_cos"].min() > 1 - 1e-9, f
    for f in fingers[1:]:
        np.testing.assert_allclose(out[f"pinch_{f}_robot_m"], out[f"pinch_{f}_human_m"], atol=1e-6)
    # without the mirror (the old behaviour) the same data is far off
    import handpipe.stages.retarget as rtm

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(rtm, "MIRROR_RATIO", 0.0)
        old = _rt(left, right.fingertips(q), fingers, right, smooth=False)
    assert old["residual_m"].median() > 0.01


@pytest.mark.parametrize("objective,per_finger", [("position", False), ("position", True), ("vector", False),
                                                  ("dexpilot", False), ("dexpilot", True)])
def test_left_hand_result_is_the_right_hands(tmp_path, objective, per_finger):
    # human24 data onto a right hand and onto its mirror image: the mirror (R with det −1, per-finger maps too)
    # makes the two problems one, so the joints, fidelity cosines and pinch distances agree
    human = load_hand("human24")
    right, left = _toy_pair(tmp_path)
    fingers = list(right.fingers)
    qh = _smooth(human, 60, 5)
    tips = human.fingertips(qh)[:, [human.fingers.index(f) for f in fingers]]
    a = _rt(right, tips, fingers, human, objective=objective, per_finger=per_finger)
    b = _rt(left, tips, fingers, human, objective=objective, per_finger=per_finger)
    np.testing.assert_allclose(b[list(left.joint_names)].to_numpy(), a[list(right.joint_names)].to_numpy(), atol=1e-5)
    for c in [f"{f}_cos" for f in fingers] + [f"pinch_{f}_robot_m" for f in fingers[1:]] + ["residual_m", "objective_err_m"]:
        np.testing.assert_allclose(b[c], a[c], atol=1e-6, err_msg=c)
    np.testing.assert_allclose(b[[f"{f}_target_x" for f in fingers]].to_numpy(),
                               -a[[f"{f}_target_x" for f in fingers]].to_numpy(), atol=1e-9)
    assert min(b[f"{f}_cos"].median() for f in fingers) > 0.8


@pytest.mark.parametrize("robot", ["dexmart", "modular6", "right"])
def test_right_hands_unchanged_by_the_mirror_check(tmp_path, robot):
    # where no mirror is used the table is bit for bit the one without the chirality check at all
    import handpipe.stages.retarget as rtm

    human = load_hand("human24")
    h = _toy_pair(tmp_path)[0] if robot == "right" else load_hand(robot)
    fingers = [f for f in h.fingers if f in human.fingers]
    tips = human.fingertips(_smooth(human, 30, 2))[:, [human.fingers.index(f) for f in fingers]]
    a = _rt(h, tips, fingers, human, objective="vector")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(rtm, "MIRROR_RATIO", 0.0)
        b = _rt(h, tips, fingers, human, objective="vector")
    pd.testing.assert_frame_equal(a, b, check_exact=True)
    _, fmap = rtm.subject_robot(h, human, None, fingers)
    R, t, _ = rtm.open_hand_alignment(human, h, fingers)
    assert not fmap.mirrored and np.array_equal(fmap.R, R) and np.linalg.det(fmap.R) > 0


def test_cli_left_hand_mirrored_noted_recorded_and_not_with_align_none(run_cli, tmp_path):
    _, left = _toy_pair(tmp_path)
    human = load_hand("human24")
    csv = tmp_path / "tips.csv"
    _tips_csv(csv, human, _smooth(human, 20, 3))
    for align, mirrored in (("auto", True), ("none", False)):
        ds = tmp_path / align
        code, out, err = run_cli("fit", "retarget", "--fingertips", str(csv), "--robot", left.source, "--out", str(ds),
                                 "--align", align)
        assert code == 0, err
        meta = io.table_metadata(ds / "retarget" / "toy_left.parquet")["extra"]
        assert meta["mirrored"] is mirrored
        assert ("toy_left: a left hand" in out + err) is mirrored, out + err
        assert ("human targets mirrored" in out + err) is mirrored


def _left_hand_cosines(urdf, objective, mirror_ratio=None):
    import handpipe.stages.retarget as rtm

    human, robot = load_hand("human24"), load_hand(urdf)
    fingers = list(robot.fingers)
    tips = human.fingertips(_smooth(human, 40, 6))[:, [human.fingers.index(f) for f in fingers]]
    with pytest.MonkeyPatch.context() as mp:
        if mirror_ratio is not None:
            mp.setattr(rtm, "MIRROR_RATIO", mirror_ratio)
        out = _rt(robot, tips, fingers, human, objective=objective)
    return {f: float(out[f"{f}_cos"].median()) for f in fingers}


@pytest.mark.parametrize("hand", ["allegro_hand/allegro_hand", "shadow_hand/shadow_hand"])
@pytest.mark.parametrize("objective", ["position", "vector"])
def test_dex_urdf_left_hands_follow_the_human_directions(shared_data, hand, objective):
    # measured: vector, left = right twin, every finger >= 0.95; position, allegro left thumb 0.79 / right 0.81 (the
    # Allegro thumb's reach), shadow >= 0.93; without the mirror allegro left ring 0.40, shadow left middle 0.54 / 0.47
    left, right = (shared_data / "dex-urdf" / f"{hand}_{side}.urdf" for side in ("left", "right"))
    cos, twin = _left_hand_cosines(left, objective), _left_hand_cosines(right, objective)
    for f in cos:
        assert abs(cos[f] - twin[f]) < 0.05, (f, cos, twin)
    assert min(cos.values()) > (0.9 if objective == "vector" else 0.75), cos
    before = _left_hand_cosines(left, objective, mirror_ratio=0.0)   # no mirror: a rigid map of a right hand onto a left
    assert min(before.values()) < min(cos.values()) - 0.02, (before, cos)


@pytest.mark.parametrize("hand", ["allegro_hand/allegro_hand_right", "leap_hand/leap_hand_right"])
def test_exact_mirror_of_a_dex_urdf_right_hand_retargets_as_the_right_hand(shared_data, tmp_path, hand):
    # the exact mirror image of a right hand gets the right hand's joints (the dex-urdf left twins are not exact
    # mirrors: the left LEAP's fingers are copies of the right's and its thumb sits elsewhere, so its numbers differ)
    human = load_hand("human24")
    right = load_hand(shared_data / "dex-urdf" / f"{hand}.urdf")
    left = load_hand(_mirror_urdf(shared_data / "dex-urdf" / f"{hand}.urdf", tmp_path / "m.urdf", "mirrored_twin"))
    fingers = list(right.fingers)
    tips = human.fingertips(_smooth(human, 30, 8))[:, [human.fingers.index(f) for f in fingers]]
    a, b = (_rt(h, tips, fingers, human, objective="vector") for h in (right, left))
    np.testing.assert_allclose(b[list(left.joint_names)].to_numpy(), a[list(right.joint_names)].to_numpy(), atol=1e-5)
    for f in fingers:
        np.testing.assert_allclose(b[f"{f}_cos"], a[f"{f}_cos"], atol=1e-6)


def test_compare_synergies_onto_a_left_hand_says_it_mirrored(run_cli, make_glove, write_dataset, tmp_path):
    """fit compare-synergies --retarget-onto goes through the same frame map as fit retarget: a left robot hand's
    postures come from mirrored targets, and the command says so (it mirrored without a word)."""
    right = _right_hand_urdf(tmp_path / "toy_right.urdf")
    left = _mirror_urdf(right, tmp_path / "toy_left.urdf", "toy_left")
    ds = write_dataset(tmp_path, make_glove(n_subjects=2))
    code, _, err = run_cli("fit", "synergies", "--in", str(ds), "--group-by", "grasp,subject", "--name", "human")
    assert code == 0, err
    for urdf, name in ((left, "toy_left"), (right, "toy_right")):
        robot = load_hand(str(urdf))
        rob = tmp_path / f"{name}.parquet"
        pd.DataFrame(robot.random_q(300, rng=1, margin=0.1), columns=list(robot.joint_names)).to_parquet(rob)
        code, _, err = run_cli("fit", "synergies", "--in", str(rob), "--joints", ",".join(robot.joint_names),
                               "--out", str(tmp_path / f"fit_{name}"))
        assert code == 0, err
        out = tmp_path / f"cmp_{name}.parquet"
        code, _, err = run_cli("fit", "compare-synergies", str(ds / "synergies" / "human"), str(tmp_path / f"fit_{name}"),
                               "--retarget-onto", str(urdf), "--steps", "3", "--out", str(out))
        assert code == 0, err
        assert ("toy_left: a left hand" in err) == (name == "toy_left"), err
        assert io.table_metadata(out)["extra"]["mirrored"] == (name == "toy_left")
