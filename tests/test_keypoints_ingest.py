"""handpipe ingest keypoints: real files (checked against numbers read independently from them), synthetic
round trips, quarantine and errors."""
from __future__ import annotations

import json
import re

import numpy as np
import pandas as pd
import pytest

from handpipe.pipeline import io
from handpipe.schemas import HUMAN24_JOINTS, SchemaError, load_keypoint_format, load_keypoint_layout
from handpipe.stages.handmodel import load_hand
from handpipe.stages.keypoints.fk import keypoints21
from handpipe.stages.keypoints.synth import keypoints_from_joints

L = load_keypoint_layout()
TIPS = [4, 8, 12, 16, 20]


def _src(df: pd.DataFrame) -> np.ndarray:
    return np.stack([df[[f"{n}_src_{a}" for a in "xyz"]].to_numpy(float) for n in L.names], axis=1)


def _hand(df: pd.DataFrame) -> np.ndarray:
    return np.stack([df[[f"{n}_{a}" for a in "xyz"]].to_numpy(float) for n in L.names], axis=1)


def _project(P: np.ndarray, fx, fy, cx, cy) -> np.ndarray:
    return np.stack([fx * P[..., 0] / P[..., 2] + cx, fy * P[..., 1] / P[..., 2] + cy], axis=-1)


def _check_hand_frame(df: pd.DataFrame) -> None:
    """Independent of the ingest code: distances are kept, the wrist is the origin, the middle MCP on +y,
    index and little MCP on the same height, the thumb base on the index side (right-hand convention)."""
    H, S = _hand(df), _src(df)
    np.testing.assert_allclose(H[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(H - H[:, :1], axis=2), np.linalg.norm(S - S[:, :1], axis=2), atol=1e-9)
    mm = L.index("middle_mcp")
    np.testing.assert_allclose(H[:, mm, [0, 2]], 0.0, atol=1e-9)
    assert (H[:, mm, 1] > 0).all()
    np.testing.assert_allclose(H[:, L.index("index_mcp"), 2], H[:, L.index("little_mcp"), 2], atol=1e-9)
    assert (H[:, L.index("index_mcp"), 0] < 0).all() and (H[:, L.index("little_mcp"), 0] > 0).all()
    assert (H[:, L.index("thumb_cmc"), 0] < 0).all()


# --------------------------------------------------------------------------- real data
def test_rhd_real_file(run_cli, shared_data, tmp_path):
    f = shared_data / "hand-keypoints" / "rhd" / "test_rhd.json"
    code, out, err = run_cli("ingest", "keypoints", str(f), "--out", str(tmp_path / "ds"))
    assert code == 0, err
    kp = io.read_table(tmp_path / "ds" / "keypoints").sort_values("frame").reset_index(drop=True)
    d = json.loads(f.read_text())
    ann = sorted(d["annotations"], key=lambda a: a["image_id"])
    cams = {im["id"]: im["cam_param"] for im in d["images"]}
    assert list(kp["frame"]) == [a["image_id"] for a in ann]
    assert list(kp["hand"]) == [a["hand_type"] for a in ann]
    assert list(kp["mirrored"]) == [a["hand_type"] == "left" for a in ann]
    S = _src(kp)
    for i, a in enumerate(ann):
        jc = np.array(a["joint_cam"]) / 1000.0
        # RHD: wrist, then per finger tip -> base: the tips are RHD joints 1, 5, 9, 13, 17
        np.testing.assert_allclose(S[i, TIPS], jc[[1, 5, 9, 13, 17]], atol=1e-9)
        np.testing.assert_allclose(S[i, 0], jc[0], atol=1e-9)
        c = cams[a["image_id"]]
        uv = _project(S[i], *c["focal"], *c["princpt"])
        # the canonical joint k is RHD joint perm[k]: the 2D annotation of the same joint
        perm = [0] + [1 + 4 * f + (3 - j) for f in range(5) for j in range(4)]
        assert np.abs(uv - np.array(a["keypoints"])[perm, :2]).max() < 1.0
    _check_hand_frame(kp)
    ft = io.read_table(tmp_path / "ds" / "fingertips").sort_values("frame").reset_index(drop=True)
    H = _hand(kp)
    for k, fng in enumerate(("thumb", "index", "middle", "ring", "little")):
        np.testing.assert_allclose(ft[[f"{fng}_tip_{a}" for a in "xyz"]].to_numpy(), H[:, TIPS[k]])


def test_dexycb_real_frame(run_cli, shared_data, tmp_path):
    d = shared_data / "dexycb-frame"
    code, out, err = run_cli("ingest", "keypoints", str(d / "labels.npz"), "--out", str(tmp_path / "ds"),
                             "--camera", str(d / "836212060125_640x480.yml"), "--hand", "right")
    assert code == 0, err
    kp = io.read_table(tmp_path / "ds" / "keypoints")
    z = np.load(d / "labels.npz")
    j3, j2 = z["joint_3d"][0].astype(float), z["joint_2d"][0].astype(float)
    S = _src(kp)[0]
    np.testing.assert_allclose(S, j3, atol=1e-7)  # DexYCB's order is the canonical one
    np.testing.assert_allclose(S[TIPS], j3[[4, 8, 12, 16, 20]], atol=1e-7)
    # the colour intrinsics: the first fx, fy, ppx, ppy of the file (its 'color:' block; the YAML has a python tuple tag)
    text = (d / "836212060125_640x480.yml").read_text()
    c = {k: float(re.search(rf"{k}: ([-0-9.e]+)", text).group(1)) for k in ("fx", "fy", "ppx", "ppy")}
    uv = _project(S, c["fx"], c["fy"], c["ppx"], c["ppy"])
    assert np.abs(uv - j2).max() < 1.0
    meta = io.table_metadata(tmp_path / "ds" / "keypoints")
    assert abs(meta["extra"]["camera"]["fx"] - c["fx"]) < 1e-9
    _check_hand_frame(kp)


def test_interhand_real_triple_world_and_camera(run_cli, shared_data, tmp_path):
    d = shared_data / "hand-keypoints" / "interhand2.6m"
    code, out, err = run_cli("ingest", "keypoints", str(d), "--out", str(tmp_path / "w"))
    assert code == 0, err
    kp = io.read_table(tmp_path / "w" / "keypoints")
    j3 = json.loads((d / "test_interhand2.6m_joint_3d.json").read_text())
    data = json.loads((d / "test_interhand2.6m_data.json").read_text())
    n_hands = sum(2 if e["hand_type"] == "interacting" else 1 for c in j3.values() for e in c.values())
    assert len(kp) == n_hands
    S = _src(kp)
    for i, r in kp.iterrows():
        cap = next(im["capture"] for im in data["images"] if im["frame_idx"] == r["frame"])
        wc = np.array(j3[str(cap)][str(r["frame"])]["world_coord"]) / 1000.0
        off = 0 if r["hand"] == "right" else 21
        # InterHand: per hand thumb tip -> base, ..., little tip -> base, wrist last
        np.testing.assert_allclose(S[i, TIPS], wc[off + np.array([0, 4, 8, 12, 16])], atol=1e-9)
        np.testing.assert_allclose(S[i, 0], wc[off + 20], atol=1e-9)
    assert set(kp["src_frame"]) == {"world"}
    _check_hand_frame(kp)
    # camera frame: every joint of the annotated hand projects inside the image's annotated box
    code, out, err = run_cli("ingest", "keypoints", str(d / "test_interhand2.6m_data.json"), "--frame", "camera",
                             "--out", str(tmp_path / "c"))
    assert code == 0, err
    kc = io.read_table(tmp_path / "c" / "keypoints")
    cams = json.loads((d / "test_interhand2.6m_camera.json").read_text())
    for i, r in kc.iterrows():
        im = next(im for im in data["images"] if im["frame_idx"] == r["frame"])
        an = next(a for a in data["annotations"] if a["image_id"] == im["id"])
        c = cams[str(im["capture"])]
        uv = _project(_src(kc)[i], *c["focal"][im["camera"]], *c["princpt"][im["camera"]])
        x, y, w, h = an["bbox"]
        assert (uv[:, 0] > x - 1).all() and (uv[:, 0] < x + w + 1).all() and (uv[:, 1] > y - 1).all() and (uv[:, 1] < y + h + 1).all()
    # distances do not depend on the frame
    np.testing.assert_allclose(np.sort(np.linalg.norm(_src(kc) - _src(kc)[:, :1], axis=2).ravel()),
                               np.sort(np.linalg.norm(S - S[:, :1], axis=2).ravel()), atol=1e-9)


# --------------------------------------------------------------------------- synthetic
def _joints(n=60, seed=0, cmc_zero=True):
    h = load_hand("human24")
    rng = np.random.default_rng(seed)
    q = h.random_q(n, rng, margin=0.1)
    if cmc_zero:
        for j in ("index_cmc", "middle_cmc", "ring_cmc", "little_cmc"):
            q[:, HUMAN24_JOINTS.index(j)] = 0.0
    df = pd.DataFrame(q, columns=HUMAN24_JOINTS)
    df.insert(0, "subject", "S1")
    df.insert(1, "session", "1")
    df.insert(2, "trial", "t1")
    df.insert(3, "frame", np.arange(n))
    df.insert(4, "t", np.arange(n) / 30.0)
    return h, q, df


def test_csv_round_trip_hand_frame_is_the_model_frame(run_cli, tmp_path):
    """With the CMC joints at zero the keypoint hand frame is the model's: hand-frame keypoints = FK."""
    h, q, df = _joints()
    kp_csv = keypoints_from_joints(df, {"S1": h}, 0.0, np.random.default_rng(1))
    kp_csv.to_csv(tmp_path / "k.csv", index=False)
    code, out, err = run_cli("ingest", "keypoints", str(tmp_path / "k.csv"), "--out", str(tmp_path / "ds"))
    assert code == 0, err
    kp = io.read_table(tmp_path / "ds" / "keypoints").sort_values("frame")
    np.testing.assert_allclose(_hand(kp), keypoints21(h, q), atol=1e-9)
    sj = io.read_table(tmp_path / "ds" / "subjects" / "subjects.parquet")
    for f, v in h.finger_lengths().items():
        assert abs(sj[f"{f}_length_m"].iloc[0] - v) < 1e-9
    pp = io.read_table(tmp_path / "ds" / "palm_pose")
    assert (pp["method"] == "keypoints").all() and pp["residual_m"].max() < 1e-9
    # the fingertips table is the RGB-D stage's: fit retarget reads it unchanged
    code, out, err = run_cli("fit", "retarget", "--in", str(tmp_path / "ds"), "--robot", "human24")
    assert code == 0, err
    rt = io.read_table(tmp_path / "ds" / "retarget" / "human24.parquet")
    assert len(rt) == len(kp) and np.nanmedian(rt["residual_m"]) < 1e-3


def test_left_hand_is_mirrored_and_flagged(run_cli, tmp_path):
    h, q, df = _joints(20)
    right = keypoints_from_joints(df, {"S1": h}, 0.0, np.random.default_rng(1))
    left = keypoints_from_joints(df, {"S1": h}, 0.0, np.random.default_rng(1), left_subjects=["S1"])
    for name, tab in (("r", right), ("l", left)):
        tab.to_csv(tmp_path / f"{name}.csv", index=False)
        assert run_cli("ingest", "keypoints", str(tmp_path / f"{name}.csv"), "--out", str(tmp_path / name))[0] == 0
    kr = io.read_table(tmp_path / "r" / "keypoints").sort_values("frame")
    kl = io.read_table(tmp_path / "l" / "keypoints").sort_values("frame")
    assert not kr["mirrored"].any() and kl["mirrored"].all() and set(kl["hand"]) == {"left"}
    np.testing.assert_allclose(_hand(kl), _hand(kr), atol=1e-9)
    np.testing.assert_allclose(_src(kl)[..., 0], -_src(kr)[..., 0], atol=1e-12)  # source coordinates as given


def test_quarantine_reasons_and_nothing_dropped(run_cli, tmp_path):
    h, q, df = _joints(40)
    tab = keypoints_from_joints(df, {"S1": h}, 0.0, np.random.default_rng(1))
    xyz_cols = [c for c in tab.columns if c.endswith(("_x", "_y", "_z"))]
    tab.loc[3, xyz_cols] = -1.0                                   # DexYCB-style "no hand"
    tab.loc[5, ["wrist_x", "wrist_y", "wrist_z"]] = np.nan         # no hand frame
    tab.loc[7, ["index_tip_x"]] = tab.loc[7, "index_tip_x"] + 0.2  # a 20 cm bone
    tab.loc[9, ["ring_tip_x", "ring_tip_y", "ring_tip_z"]] = np.nan  # one missing joint: kept
    tab.to_csv(tmp_path / "k.csv", index=False)
    with open(tmp_path / "k.csv", "a") as f:
        f.write("S1,1,t1,40,1.3,right," + ",".join(["abc"] * 63) + "\n")
    code, out, err = run_cli("ingest", "keypoints", str(tmp_path / "k.csv"), "--out", str(tmp_path / "ds"))
    assert code == 0, err
    qt = io.read_table(tmp_path / "ds" / "quarantine" / "keypoints.parquet").sort_values("line")
    assert list(qt["line"]) == [5, 7, 9, 42]  # CSV lines (header = line 1)
    r = list(qt["reason"])
    assert "-1" in r[0] and "wrist" in r[1] and "index_dip→index_tip" in r[2] and "numbers" in r[3]
    kp = io.read_table(tmp_path / "ds" / "keypoints")
    assert len(kp) + len(qt) == 41
    row = kp[kp["frame"] == 9].iloc[0]
    assert np.isnan(row["ring_tip_x"]) and row["ring_tip_conf"] == 0.0
    assert "quarantined 4" in out


def test_units_mistake_is_one_clear_error(run_cli, tmp_path):
    h, q, df = _joints(10)
    tab = keypoints_from_joints(df, {"S1": h}, 0.0, np.random.default_rng(1))
    xyz_cols = [c for c in tab.columns if c.endswith(("_x", "_y", "_z"))]
    tab[xyz_cols] *= 1000.0
    tab.to_csv(tmp_path / "mm.csv", index=False)
    code, out, err = run_cli("ingest", "keypoints", str(tmp_path / "mm.csv"), "--out", str(tmp_path / "ds"))
    assert code == 1 and "--units=mm" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "ds" / "keypoints").exists()
    code, out, err = run_cli("ingest", "keypoints", str(tmp_path / "mm.csv"), "--units", "mm", "--out", str(tmp_path / "ds"))
    assert code == 0, err


def test_npy_and_mediapipe_readers(run_cli, tmp_path):
    h, q, df = _joints(8)
    P = keypoints21(h, q) + np.array([0.0, 0.0, 0.5])
    np.save(tmp_path / "seq.npy", P)
    # MediaPipe Tasks JSON (hand_world_landmarks + handedness) and legacy Solutions JSON (multi_hand_*)
    tasks = [{"timestamp_ms": 100 * i, "hand_world_landmarks": [[{"x": x, "y": y, "z": z} for x, y, z in P[i]]],
              "handedness": [[{"category_name": "Right", "score": 0.9}]]} for i in range(8)]
    sols = [{"multi_hand_world_landmarks": [{"landmark": [{"x": x, "y": y, "z": z} for x, y, z in P[i]]}],
             "multi_handedness": [{"classification": [{"label": "Left", "score": 0.8}]}]} for i in range(8)]
    (tmp_path / "tasks.json").write_text(json.dumps(tasks))
    (tmp_path / "sols.json").write_text(json.dumps({"frames": sols}))
    mp_names = load_keypoint_format("mediapipe").source_names
    pd.DataFrame({f"{n.lower()}_{a}": P[:, j, k] for j, n in enumerate(mp_names) for k, a in enumerate("xyz")}).to_csv(
        tmp_path / "mp.csv", index=False)
    for name in ("seq.npy", "tasks.json", "sols.json", "mp.csv"):
        code, out, err = run_cli("ingest", "keypoints", str(tmp_path / name), "--out", str(tmp_path / name.replace(".", "_")))
        assert code == 0, (name, err)
        kp = io.read_table(tmp_path / name.replace(".", "_") / "keypoints").sort_values("frame")
        S = _src(kp)
        if name == "sols.json":  # a left hand: source coordinates as given, hand frame mirrored
            assert kp["mirrored"].all()
        np.testing.assert_allclose(S, P, atol=1e-6 if name == "mp.csv" else 1e-12)
        # a right hand labelled left is mirrored into the mirror image of the right hand: z (palm normal) flips
        np.testing.assert_allclose(_hand(kp), keypoints21(h, q) * ([1, 1, -1] if name == "sols.json" else 1), atol=1e-6)
    kt = io.read_table(tmp_path / "tasks_json" / "keypoints").sort_values("frame")
    np.testing.assert_allclose(kt["t"], np.arange(8) * 0.1)


def test_format_files_are_permutations_and_errors_name_the_field(run_cli, tmp_path):
    for name in ("csv", "npy", "mediapipe", "dexycb", "interhand", "rhd", "coco"):
        f = load_keypoint_format(name)
        assert sorted(f.permutation(L)) == list(range(21))
    bad = tmp_path / "t.json"
    bad.write_text(json.dumps({"name": "t", "reader": "csv", "order": ["wrist"] * 21}))
    with pytest.raises(SchemaError, match="field order"):
        load_keypoint_format(str(bad))
    code, out, err = run_cli("ingest", "keypoints", str(tmp_path / "nothing.csv"), "--out", str(tmp_path / "ds"))
    assert code == 1 and "nothing.csv" in err


def test_simulate_keypoints_is_opt_in_and_leaves_the_other_files_alone(run_cli, tmp_path):
    from handpipe.stages.simulate import run_simulation

    run_simulation(tmp_path / "a", n_subjects=1, grasps="pen:write", seed=3, rgbd=False, rate=40.0)
    run_simulation(tmp_path / "b", n_subjects=1, grasps="pen:write", seed=3, rgbd=False, rate=40.0, keypoints=0.002)
    assert not (tmp_path / "a" / "keypoints").exists()
    for p in sorted((tmp_path / "a").rglob("*")):
        if p.is_file() and p.name not in ("simulation.json", "README.md"):
            assert p.read_bytes() == (tmp_path / "b" / p.relative_to(tmp_path / "a")).read_bytes(), p
    assert "--keypoints" in (tmp_path / "b" / "README.md").read_text()
    code, out, err = run_cli("ingest", "keypoints", str(tmp_path / "b" / "keypoints"), "--out", str(tmp_path / "ds"))
    assert code == 0, err
    kp = io.read_table(tmp_path / "ds" / "keypoints").sort_values(["trial", "frame"]).reset_index(drop=True)
    truth = pd.read_parquet(tmp_path / "b" / "truth" / "joints.parquet").sort_values(["trial", "frame"]).reset_index(drop=True)
    assert len(kp) == len(truth) and (kp["trial"] == truth["trial"]).all() and np.allclose(kp["t"], truth["t"])
    # bone lengths of the noisy keypoints scatter around the true hand's by the noise (2 mm per coordinate)
    from handpipe.stages.subjects import make_subjects
    h = make_subjects(1, 3)[0].model()
    P = keypoints21(h, truth[list(HUMAN24_JOINTS)].to_numpy())
    S = _src(kp)
    d_true = np.linalg.norm(P[:, 8] - P[:, 0], axis=1)
    d_meas = np.linalg.norm(S[:, 8] - S[:, 0], axis=1)
    assert abs(np.std(d_meas - d_true) - 0.002 * np.sqrt(2)) < 0.0005


def test_camera_file_extrinsics_move_world_keypoints_into_the_camera(run_cli, tmp_path):
    h, q, df = _joints(12)
    tab = keypoints_from_joints(df, {"S1": h}, 0.0, np.random.default_rng(1))
    tab.to_csv(tmp_path / "w.csv", index=False)
    c, s = np.cos(0.4), np.sin(0.4)
    R, t = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.array([0.1, -0.2, 0.3])
    (tmp_path / "cam.json").write_text(json.dumps({"fx": 600, "fy": 600, "cx": 320, "cy": 240, "R": R.tolist(), "t": t.tolist()}))
    code, out, err = run_cli("ingest", "keypoints", str(tmp_path / "w.csv"), "--frame", "world", "--camera",
                             str(tmp_path / "cam.json"), "--out", str(tmp_path / "ds"))
    assert code == 0, err
    kp = io.read_table(tmp_path / "ds" / "keypoints").sort_values("frame")
    P = np.stack([tab[[f"{n}_{a}" for a in "xyz"]].to_numpy() for n in L.names], axis=1)
    np.testing.assert_allclose(_src(kp), P @ R.T + t, atol=1e-12)
    assert set(kp["src_frame"]) == {"camera"}
    (tmp_path / "bad.json").write_text(json.dumps({"R": [[2, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 0]}))
    code, out, err = run_cli("ingest", "keypoints", str(tmp_path / "w.csv"), "--camera", str(tmp_path / "bad.json"),
                             "--out", str(tmp_path / "ds2"))
    assert code == 1 and "rotation" in err


# --------------------------------------------------------------------------- incremental ingest, rejects, timestamps
def _kp_csv(path, trial="t1", n=30, seed=0, subject=None):
    """A keypoints CSV of one trial (no subject column unless given: --subject names it)."""
    h, q, df = _joints(n, seed=seed)
    tab = keypoints_from_joints(df, {"S1": h}, 0.0, np.random.default_rng(seed + 1))
    tab["trial"] = trial
    tab = tab.drop(columns=["subject"]) if subject is None else tab.assign(subject=subject)
    tab.to_csv(path, index=False)
    return tab


def _by_subject(ds, table):
    return io.read_table(ds / table).groupby("subject").size().to_dict()


def test_ingest_keypoints_adds_recordings_and_keeps_rgbd_subjects(run_cli, repo, tmp_path, monkeypatch):
    """ingest keypoints merges per recording as ingest glove / rgbd do: the RGB-D subject's fingertips, palm poses and
    subjects row stay; a second keypoints file adds its recording; the same file again replaces its own."""
    rgbd = repo / "sample_data" / "rgbd" / "su01"
    if not rgbd.is_dir():
        pytest.skip("sample_data/rgbd is absent (make sample-data)")
    ds = tmp_path / "ds"
    code, _, err = run_cli("ingest", "rgbd", str(rgbd), "--out", str(ds), "-j1")
    assert code == 0, err
    n_rgbd = _by_subject(ds, "fingertips")
    (rs,) = n_rgbd   # the RGB-D subject
    _kp_csv(tmp_path / "a.csv", "t1", 30)
    _kp_csv(tmp_path / "b.csv", "t2", 20, seed=3)
    code, out, err = run_cli("ingest", "keypoints", str(tmp_path / "a.csv"), "--out", str(ds), "--subject", "S9")
    assert code == 0, err
    assert "subjects: added 1, replaced 0, kept 1 subject(s)" in out
    code, out, err = run_cli("ingest", "keypoints", str(tmp_path / "b.csv"), "--out", str(ds), "--subject", "S9")
    assert code == 0, err
    assert "keypoints: added 1, replaced 0, kept 1 recording(s) of the dataset (50 frames in all" in out
    for t in ("fingertips", "palm_pose"):
        assert _by_subject(ds, t) == {**n_rgbd, "S9": 50}, t
        d = io.read_table(ds / t)
        assert not d.duplicated(["subject", "sample"]).any()   # S9's samples continue after the kept ones
    assert _by_subject(ds, "keypoints") == {"S9": 50}
    assert set(io.read_table(ds / "subjects" / "subjects.parquet")["subject"]) == {rs, "S9"}
    assert _by_subject(ds, "frames") == n_rgbd and set(_by_subject(ds, "markers")) == {rs}
    # the same file again (typed another way): its recording replaced, nothing doubled
    monkeypatch.chdir(tmp_path)
    code, out, err = run_cli("ingest", "keypoints", "a.csv", "--out", str(ds), "--subject", "S9", "--force")
    assert code == 0, err
    assert "keypoints: added 0, replaced 1, kept 1 recording(s)" in out
    assert _by_subject(ds, "fingertips") == {**n_rgbd, "S9": 50}
    # the RGB-D subject cannot take keypoints (its subjects row holds the panel mount), nor can --replace drop it
    for extra in (("--subject", rs), ("--subject", "S9", "--replace")):
        code, out, err = run_cli("ingest", "keypoints", str(tmp_path / "a.csv"), "--out", str(ds), *extra, "--force")
        assert code == 1 and len(err.strip().splitlines()) == 1 and "nothing written" in err and "RGB-D" in err, err
    assert _by_subject(ds, "fingertips") == {**n_rgbd, "S9": 50}
    code, out, err = run_cli("dataset", "check", str(ds))
    assert code == 0, out + err
    # and the reverse: ingest rgbd --replace would drop the keypoint subjects' fingertips; a keypoints subject's
    # RGB-D session would replace its subjects row
    code, out, err = run_cli("ingest", "rgbd", str(rgbd), "--out", str(ds), "-j1", "--replace", "--force")
    assert code == 1 and "--replace expected a dataset without keypoint recordings, found 2" in err, err
    assert _by_subject(ds, "fingertips") == {**n_rgbd, "S9": 50}
    ds2 = tmp_path / "ds2"
    assert run_cli("ingest", "keypoints", str(tmp_path / "a.csv"), "--out", str(ds2), "--subject", rs)[0] == 0
    code, out, err = run_cli("ingest", "rgbd", str(rgbd), "--out", str(ds2), "-j1")
    assert code == 1 and f"found subject {rs} from ingest keypoints" in err and len(err.strip().splitlines()) == 1, err
    assert _by_subject(ds2, "keypoints") == {rs: 30} and not (ds2 / "frames").exists()


def test_ingest_keypoints_replace_and_quarantine_per_source(run_cli, tmp_path, monkeypatch):
    """Without RGB-D: two files are both kept; --replace keeps only the last; a quarantine row's source is the
    resolved absolute path, so the same file typed differently replaces its rows instead of doubling them."""
    tab = _kp_csv(tmp_path / "a.csv", "t1", 30)
    xyz = [c for c in tab.columns if c.endswith(("_x", "_y", "_z"))]
    tab.loc[4, xyz] = 0.0
    tab.drop(columns=["subject"], errors="ignore").to_csv(tmp_path / "a.csv", index=False)
    _kp_csv(tmp_path / "b.csv", "t2", 20, seed=3)
    ds = tmp_path / "ds"
    monkeypatch.chdir(tmp_path)
    for f in ("a.csv", "b.csv", str(tmp_path / "a.csv")):
        code, out, err = run_cli("ingest", "keypoints", f, "--out", "ds", "--force")
        assert code == 0, err
    assert _by_subject(ds, "keypoints") == {"S01": 49} and _by_subject(ds, "fingertips") == {"S01": 49}
    q = io.read_table(ds / "quarantine" / "keypoints.parquet")
    assert list(q["source"]) == [str((tmp_path / "a.csv").resolve())] and list(q["line"]) == [6]
    kp = io.read_table(ds / "keypoints")
    assert set(kp["source"]) == {str((tmp_path / n).resolve()) for n in ("a.csv", "b.csv")}
    code, out, err = run_cli("ingest", "keypoints", "b.csv", "--out", "ds", "--replace")
    assert code == 0, err
    assert _by_subject(ds, "keypoints") == {"S01": 20} and len(io.read_table(ds / "quarantine" / "keypoints.parquet")) == 0


def test_every_frame_rejected_is_one_line_and_nothing_written(run_cli, tmp_path):
    np.save(tmp_path / "allzero.npy", np.zeros((10, 21, 3)))
    code, out, err = run_cli("ingest", "keypoints", str(tmp_path / "allzero.npy"), "--out", str(tmp_path / "X"))
    assert code == 1, out
    line, = err.strip().splitlines()
    assert "allzero.npy" in line and "all 10 frames rejected" in line and "every joint is 0" in line
    assert "nothing written" in line and "missing column" not in line
    assert not (tmp_path / "X" / "keypoints").exists()


def test_huge_coordinate_is_quarantined_without_numpy_warnings(run_cli, tmp_path):
    import warnings

    h, q, _ = _joints(10)
    P = keypoints21(h, q) + np.array([0.0, 0.0, 0.5])
    P[3, 8, 0], P[5, 0, 1], P[7, 2] = 1e300, -1e300, 1e300   # a fingertip, the wrist (a palm point), a whole joint
    np.save(tmp_path / "big.npy", P)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code, out, err = run_cli("ingest", "keypoints", str(tmp_path / "big.npy"), "--out", str(tmp_path / "ds"))
    assert code == 0, err
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)], [str(w.message) for w in caught]
    assert "Warning" not in err
    qt = io.read_table(tmp_path / "ds" / "quarantine" / "keypoints.parquet")
    assert sorted(qt["line"]) == [3, 5, 7] and "quarantined 3" in out


def test_timestamps_going_backwards_are_quarantined(run_cli, tmp_path):
    tab = _kp_csv(tmp_path / "k.csv", "t1", 40)
    tab.loc[tab["frame"] == 20, "t"] = -5.0
    tab.loc[tab["frame"] == 30, "t"] = np.inf
    tab.to_csv(tmp_path / "k.csv", index=False)
    code, out, err = run_cli("ingest", "keypoints", str(tmp_path / "k.csv"), "--out", str(tmp_path / "ds"))
    assert code == 0, err
    qt = io.read_table(tmp_path / "ds" / "quarantine" / "keypoints.parquet").sort_values("line")
    assert list(qt["line"]) == [22, 32] and "quarantined 2" in out   # header = line 1
    assert "not going backwards" in qt["reason"].iloc[0] and "t=-5.0" in qt["reason"].iloc[0]
    assert "finite timestamp" in qt["reason"].iloc[1]
    kp = io.read_table(tmp_path / "ds" / "keypoints")
    assert len(kp) == 38 and (np.diff(kp.sort_values("frame")["t"]) > 0).all()
