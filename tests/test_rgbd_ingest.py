"""handpipe ingest rgbd on rendered sessions with known truth (accuracy, occlusion, clicks, layouts, errors)
and on the real DexYCB frame."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

import rgbd_synth as rs
from handpipe.pipeline import io
from handpipe.schemas import FINGERS
from handpipe.stages.rgbd.palm import quaternion_to_rotation, rotation_angle
from handpipe.stages.rgbd.render import Box


def _tips(ft: pd.DataFrame) -> np.ndarray:
    return np.stack([ft[[f"{f}_tip_{a}" for a in "xyz"]].to_numpy() for f in FINGERS], axis=1)


@pytest.fixture(scope="module")
def session(run_cli, tmp_path_factory):
    root = tmp_path_factory.mktemp("rgbd")
    # the subject holds the open hand for 3 frames (averaged by the calibration), then 24 grasps
    truth = rs.make_session(root / "rec" / "S2_t1", 24, seed=1, n_open=3)
    ds = root / "ds"
    code, out, err = run_cli("-q", "ingest", "rgbd", str(root / "rec"), "--out", str(ds), "--jobs", "2", "--chunk", "8")
    assert code == 0, err
    return root, ds, truth


def test_fingertip_accuracy_in_the_hand_frame(session):
    _, ds, truth = session
    ft = io.read_table(ds / "fingertips").sort_values("frame").reset_index(drop=True)
    est = _tips(ft)
    tru = np.stack([t.tips_hand for t in truth])
    err = np.linalg.norm(est - tru, axis=-1) * 1000
    ok = np.isfinite(err)
    assert ok.mean() >= 0.6, f"only {ok.mean():.0%} of fingertips reported"
    assert np.median(err[ok]) <= 2.0 and np.percentile(err[ok], 95) <= 5.0, (np.median(err[ok]), np.percentile(err[ok], 95))
    # the open-hand frames see every tip
    assert ok[:3].all() and ft["open_hand"].iloc[:3].all() and not ft["open_hand"].iloc[3:].any()
    # a tip is NaN exactly when its marker is not trusted, and then its truth was mostly hidden
    vis = np.array([[t.visible[f"{f}_tip"] for f in FINGERS] for t in truth])
    assert (vis[~ok] < 0.45).mean() > 0.8
    assert list(ft.columns[:5]) == ["subject", "session", "trial", "frame", "sample"]
    assert ft["sample"].is_unique and (ft["subject"] == "S2").all()


def test_palm_rotation_and_subject_calibration(session):
    _, ds, truth = session
    pp = io.read_table(ds / "palm_pose").sort_values("frame")
    R = quaternion_to_rotation(pp[["qw", "qx", "qy", "qz"]].to_numpy())
    R_true = np.stack([np.linalg.inv(t.T_cam_hand)[:3, :3] for t in truth])
    ang = np.degrees(rotation_angle(R, R_true))
    assert (pp["status"] == "ok").all()
    # issue 5: palm rotation within 1° — on every frame, open-hand calibration error included
    assert np.max(ang) <= 1.0 and np.median(ang) <= 0.5, ang
    # the hand origin (wrist) in the camera frame: -Rᵀ·t (t itself is the camera seen from the hand,
    # 0.5 m away, so it carries the rotation error times 0.5 m)
    origin = -np.einsum("nji,nj->ni", R, pp[["tx", "ty", "tz"]].to_numpy())
    o_true = np.stack([t.T_cam_hand[:3, 3] for t in truth])
    assert np.median(np.linalg.norm(origin - o_true, axis=1)) < 0.003
    assert (pp["residual_m"] < 0.002).all()
    subj = io.read_table(ds / "subjects" / "subjects.parquet")
    assert len(subj) == 1 and bool(subj["calibrated"].iloc[0]) and subj["open_hand_frames"].iloc[0] == 3
    for f in FINGERS:
        assert subj[f"{f}_length_m"].iloc[0] == pytest.approx(rs.LENGTHS[f], abs=0.0015)
    mount = np.array([subj[f"mount_t{a}"].iloc[0] for a in "xyz"])
    assert np.linalg.norm(mount - np.array([0.0, 0.042, 0.015])) < 0.003


def test_palm_rotation_with_known_panel_mount(run_cli, tmp_path):
    """Per-frame palm fit alone (no calibration error): a subject without an open-hand frame uses the nominal mount."""
    truth = rs.make_session(tmp_path / "rec" / "t1", 10, seed=7)
    csv = (tmp_path / "rec" / "t1" / "frames.csv")
    df = pd.read_csv(csv)
    df["open_hand"] = 0
    df.to_csv(csv, index=False)
    code, _, err = run_cli("ingest", "rgbd", str(tmp_path / "rec"), "--out", str(tmp_path / "ds"), "--jobs", "1")
    assert code == 0 and "no open-hand frame" in err
    pp = io.read_table(tmp_path / "ds" / "palm_pose").sort_values("frame")
    R = quaternion_to_rotation(pp[["qw", "qx", "qy", "qz"]].to_numpy())
    ang = np.degrees(rotation_angle(R, np.stack([np.linalg.inv(t.T_cam_hand)[:3, :3] for t in truth])))
    assert np.max(ang) <= 1.0, ang
    subj = io.read_table(tmp_path / "ds" / "subjects" / "subjects.parquet")
    assert not subj["calibrated"].iloc[0] and np.isnan(subj["index_length_m"].iloc[0])


def test_markers_table_reports_every_label_and_occlusion(run_cli, tmp_path):
    # a box in front of the index fingertip hides it completely; the ring marker is absent altogether
    def occluder(T, hand, q):
        tip = T[:3, :3] @ hand.fingertips(q[None])[0, 1] + T[:3, 3]
        return [Box(tip - np.array([0, 0, 0.04]), (0.02, 0.02, 0.005), (90, 120, 90))]

    truth = rs.make_session(tmp_path / "rec" / "occ", 3, seed=3, extra_fn=occluder)
    code, _, err = run_cli("ingest", "rgbd", str(tmp_path / "rec"), "--out", str(tmp_path / "ds"), "--jobs", "1")
    assert code == 0, err
    mk = io.read_table(tmp_path / "ds" / "markers")
    assert len(mk) == 4 * 10 and set(mk["label"]) == {f"{f}_tip" for f in FINGERS} | {f"panel_{i}" for i in range(1, 6)}
    idx = mk[mk["label"] == "index_tip"]
    assert (idx["status"] == "missing").all() and idx["x"].isna().all() and (idx["confidence"] == 0).all()
    assert all(t.visible["index_tip"] == 0 for t in truth)
    ft = io.read_table(tmp_path / "ds" / "fingertips")
    assert ft["index_tip_x"].isna().all() and (ft["index_tip_conf"] == 0).all()
    assert ft["middle_tip_x"].notna().any()


def test_clicks_replace_detection_and_bad_rows_are_quarantined(run_cli, tmp_path):
    truth = rs.make_session(tmp_path / "rec" / "t1", 2, seed=5)
    # click the true pixel of each panel point and of the thumb marker centre in frame 1
    I = rs.INTR
    rows = ["frame,label,u,v"]
    t = truth[1]
    for i, p in enumerate(t.panel_cam, start=1):
        rows.append(f"1,panel_{i},{I.fx * p[0] / p[2] + I.cx:.3f},{I.fy * p[1] / p[2] + I.cy:.3f}")
    c = t.tips_cam[0]
    rows.append(f"1,thumb_tip,{I.fx * c[0] / c[2] + I.cx:.3f},{I.fy * c[1] / c[2] + I.cy:.3f}")
    rows.append("1,wrist,10,10")        # unknown label
    rows.append("x,panel_1,10,10")      # bad frame
    rows.append("9,panel_1,10,10")      # no such frame
    (tmp_path / "clicks.csv").write_text("\n".join(rows) + "\n")
    code, _, err = run_cli("ingest", "rgbd", str(tmp_path / "rec"), "--out", str(tmp_path / "ds"), "--no-detect",
                           "--clicks", str(tmp_path / "clicks.csv"), "--jobs", "1")
    assert code == 0, err
    mk = io.read_table(tmp_path / "ds" / "markers")
    f1 = mk[mk["frame"] == 1].set_index("label")
    assert (f1.loc[[f"panel_{i}" for i in range(1, 6)], "source"] == "click").all()
    assert (mk[mk["frame"] != 1]["source"] == "none").all()  # --no-detect: nothing else
    # clicks are surface points: the thumb click lies on the ray through its pixel at the sphere's front
    th = f1.loc["thumb_tip"]
    ray = t.tips_cam[0] / np.linalg.norm(t.tips_cam[0])
    p = np.array([th.x, th.y, th.z])
    assert np.linalg.norm(np.cross(p, ray)) < 0.002 and 0.004 < np.linalg.norm(t.tips_cam[0]) - np.linalg.norm(p) < 0.012
    pp = io.read_table(tmp_path / "ds" / "palm_pose").set_index("frame")
    R = quaternion_to_rotation(pp.loc[[1], ["qw", "qx", "qy", "qz"]].to_numpy())
    # clicked panel points (surface, window median) still give the palm to a few degrees (nominal mount:
    # no open-hand frame has clicks here)
    assert np.degrees(rotation_angle(R, np.linalg.inv(t.T_cam_hand)[None, :3, :3]))[0] < 3.0
    assert pp.loc[0, "status"] == "too_few_points"
    q = io.read_table(tmp_path / "ds" / "quarantine" / "rgbd.parquet")
    assert len(q) == 3 and set(q["line"]) == {8, 9, 10}
    assert any("wrist" in r for r in q["reason"])


def test_rerun_is_skipped_and_dataset_tables_have_units(run_cli, session):
    root, ds, _ = session
    code, _, err = run_cli("ingest", "rgbd", str(root / "rec"), "--out", str(ds), "--jobs", "2", "--chunk", "8")
    assert code == 0 and "skipped" in err
    meta = io.table_metadata(ds / "fingertips")
    assert meta["schema"]["units"]["index_tip_x"] == "m"
    fr = io.read_table(ds / "frames")
    assert {"fx", "fy", "cx", "cy", "depth_scale", "width", "height"} <= set(fr.columns)
    assert (fr["fx"] == 525.0).all() and (fr["depth_scale"] == 1000.0).all() and (fr["width"] == 640).all()
    man = json.loads((ds / "manifest.json").read_text())
    assert man["runs"][-1]["stage"] == "ingest.rgbd" and man["runs"][-1]["summary"]["frames"] == 27


def _copy_images(src: Path, n: int, dst_color: Path, dst_depth: Path, depth_mult: int = 1, ext="png"):
    dst_color.mkdir(parents=True, exist_ok=True)
    dst_depth.mkdir(parents=True, exist_ok=True)
    names = []
    for i in range(n):
        c = cv2.imread(str(src / "color" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        d = cv2.imread(str(src / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(dst_color / f"{i:05d}.{ext}"), c)
        cv2.imwrite(str(dst_depth / f"{i:05d}.png"), (d.astype(np.uint32) * depth_mult).clip(0, 65535).astype(np.uint16))
        names.append(f"{i:05d}")
    return names


def test_open3d_and_tum_layouts(run_cli, session, tmp_path):
    root, ds, truth = session
    src = root / "rec" / "S2_t1"
    # Open3D: color/ depth/ intrinsic.json (PinholeCameraIntrinsic JSON, column-major matrix)
    o3 = tmp_path / "o3d" / "take1"
    _copy_images(src, 3, o3 / "color", o3 / "depth")
    I = rs.INTR
    (o3 / "intrinsic.json").write_text(json.dumps({"width": 640, "height": 480,
                                                   "intrinsic_matrix": [I.fx, 0, 0, 0, I.fy, 0, I.cx, I.cy, 1]}))
    code, _, err = run_cli("ingest", "rgbd", str(tmp_path / "o3d"), "--out", str(tmp_path / "ds_o3d"),
                           "--subject", "S9", "--open-hand", "0", "--jobs", "1")
    assert code == 0, err
    fr = io.read_table(tmp_path / "ds_o3d" / "frames")
    assert len(fr) == 3 and set(fr["format"]) == {"open3d"} and set(fr["subject"]) == {"S9"}
    assert fr.sort_values("frame")["open_hand"].tolist() == [True, False, False]
    # TUM: rgb.txt/depth.txt with timestamps, depth in 1/5000 m, intrinsics from --intrinsics (YAML, ppx/ppy)
    tum = tmp_path / "tum" / "seq"
    names = _copy_images(src, 3, tum / "rgb", tum / "depth", depth_mult=5)
    (tum / "rgb.txt").write_text("# color images\n" + "".join(f"{100 + i / 30:.6f} rgb/{n}.png\n" for i, n in enumerate(names)))
    (tum / "depth.txt").write_text("# depth\n" + "".join(f"{100 + i / 30 + 0.004:.6f} depth/{n}.png\n" for i, n in enumerate(names)))
    (tmp_path / "cam.yaml").write_text(f"fx: {I.fx}\nfy: {I.fy}\nppx: {I.cx}\nppy: {I.cy}\n")
    code, _, err = run_cli("ingest", "rgbd", str(tum), "--out", str(tmp_path / "ds_tum"), "--intrinsics",
                           str(tmp_path / "cam.yaml"), "--open-hand", "seq:0", "--jobs", "1")
    assert code == 0, err
    ft = io.read_table(tmp_path / "ds_tum" / "fingertips").sort_values("frame")
    fr = io.read_table(tmp_path / "ds_tum" / "frames").sort_values("frame")
    assert (fr["depth_scale"] == 5000.0).all() and fr["t"].iloc[1] == pytest.approx(1 / 30, abs=1e-6)
    ref = io.read_table(ds / "fingertips").sort_values("frame").head(3)
    a, b = _tips(ft), _tips(ref)
    both = np.isfinite(a) & np.isfinite(b)
    assert both.any() and np.abs(a[both] - b[both]).max() < 2e-3  # same frames, same answer (±quantisation)
    # TUM without intrinsics: a clear error, nothing written
    code, _, err = run_cli("ingest", "rgbd", str(tum), "--out", str(tmp_path / "ds_none"))
    assert code == 1 and "--intrinsics" in err and not (tmp_path / "ds_none").exists()


@pytest.mark.parametrize("breakage, message", [
    ("depth8", "16-bit"), ("size", "size"), ("missing", "nothing there"), ("garbage", "unreadable"),
])
def test_bad_inputs_fail_cleanly_and_write_nothing(run_cli, session, tmp_path, breakage, message):
    root, _, _ = session
    rec = tmp_path / "rec" / "t"
    shutil.copytree(root / "rec" / "S2_t1", rec)
    target = rec / "depth" / "000002.png"
    if breakage == "depth8":
        cv2.imwrite(str(target), np.zeros((480, 640), np.uint8))
    elif breakage == "size":
        cv2.imwrite(str(target), np.zeros((240, 320), np.uint16))
    elif breakage == "missing":
        target.unlink()
    else:
        target.write_bytes(b"\x89PNG garbage")
    ds = tmp_path / "ds"
    code, _, err = run_cli("ingest", "rgbd", str(tmp_path / "rec"), "--out", str(ds), "--jobs", "2", "--chunk", "4")
    assert code == 1 and message in err and "000002.png" in err
    assert len(err.strip().splitlines()) <= 3
    assert not ds.exists() or not any(p.suffix == ".parquet" for p in ds.rglob("*"))


def test_help_lists_the_options(run_cli):
    code, out, _ = run_cli("ingest", "rgbd", "--help")
    assert code == 0 and "--depth-scale" in out and "--open-hand" in out and "--clicks" in out


def test_export_cloud(run_cli, session, tmp_path):
    root, _, truth = session
    ds = tmp_path / "ds"
    code, _, err = run_cli("ingest", "rgbd", str(root / "rec"), "--out", str(ds), "--export-cloud", "0", "--jobs", "2")
    assert code == 0, err
    import open3d as o3d
    plys = list((ds / "clouds").glob("*.ply"))
    assert len(plys) == 1
    pc = o3d.io.read_point_cloud(str(plys[0]))
    pts = np.asarray(pc.points)
    # the first open-hand frame's cloud holds the thumb marker's surface
    d = np.linalg.norm(pts - truth[0].tips_cam[0], axis=1)
    assert len(pts) > 2000 and d.min() < 0.011


# ---------------------------------------------------------------- the real DexYCB frame
def test_dexycb_frame_intrinsics_and_deprojection(shared_data):
    from handpipe.stages.rgbd.detect import MarkerDetector
    from handpipe.stages.rgbd.frames import read_pair
    from handpipe.stages.rgbd.intrinsics import load_intrinsics
    from handpipe.stages.rgbd.markers import load_markers

    folder = shared_data / "dexycb-frame"
    intr = load_intrinsics(folder / "836212060125_640x480.yml")
    assert intr.fx == pytest.approx(616.640869140625) and intr.cx == pytest.approx(308.548095703125)
    lab = np.load(folder / "labels.npz")
    j2, j3 = lab["joint_2d"][0].astype(float), lab["joint_3d"][0].astype(float)
    # the loaded intrinsics reproduce DexYCB's own projection of its 3D joints, and deprojection inverts it
    uv = np.stack([intr.fx * j3[:, 0] / j3[:, 2] + intr.cx, intr.fy * j3[:, 1] / j3[:, 2] + intr.cy], axis=1)
    assert np.abs(uv - j2).max() < 0.01
    assert np.abs(intr.deproject(j2[:, 0], j2[:, 1], j3[:, 2]) - j3).max() < 1e-4
    bgr, raw = read_pair(folder / "color.png", folder / "depth.png")
    # the hand is at the image edge without valid depth: joints clicked there must say no_depth, not guess
    cfg = load_markers()
    det = MarkerDetector(cfg, intr, 1000.0)
    inside = np.flatnonzero((j2[:, 0] >= 0) & (j2[:, 0] < 640) & (j2[:, 1] >= 0) & (j2[:, 1] < 480))
    assert len(inside) >= 1
    for k in inside:
        z, frac = det._window_depth(raw, *j2[k])
        w = raw[int(round(j2[k, 1])) - 4:int(round(j2[k, 1])) + 5, max(int(round(j2[k, 0])) - 4, 0):int(round(j2[k, 0])) + 5]
        assert np.isnan(z) == (not (w > 0).any())
    # where there is depth, deprojected object pixels land on the annotated object poses (pose_y, camera frame)
    seg = lab["seg"]
    centres = lab["pose_y"][:, :, 3]
    hits = 0
    for obj in np.unique(seg):
        if obj in (0, 255):
            continue
        m = (seg == obj) & (raw > 0)
        if m.sum() < 500:
            continue
        vs, us = np.nonzero(m)
        X = intr.deproject(us, vs, raw[m] / 1000.0)
        c = np.median(X, axis=0)
        hits += np.linalg.norm(centres - c, axis=1).min() < 0.06
    assert hits >= 3


def test_affine_palm_fit_option(run_cli, session, tmp_path):
    root, _, truth = session
    code, _, err = run_cli("-q", "ingest", "rgbd", str(root / "rec"), "--out", str(tmp_path / "ds"), "--fit", "affine")
    assert code == 0, err
    pp = io.read_table(tmp_path / "ds" / "palm_pose")
    assert (pp["method"] == "affine").all() and (pp["n_points"] >= 4).mean() > 0.8
    ft = io.read_table(tmp_path / "ds" / "fingertips").sort_values("frame")
    err = np.linalg.norm(_tips(ft) - np.stack([t.tips_hand for t in truth]), axis=-1) * 1000
    ok = np.isfinite(err)
    assert np.median(err[ok]) <= 3.0
    code, _, err = run_cli("ingest", "rgbd", str(root / "rec"), "--out", str(tmp_path / "ds2"), "--fit", "similarity")
    assert code == 1 and "--fit" in err


@pytest.mark.parametrize("scale,word", [(100, "farther than"), (10000, "nearer than"), (None, None)])
def test_a_wrong_depth_scale_is_named_in_a_warning(run_cli, session, tmp_path, scale, word):
    root, _, _ = session
    extra = () if scale is None else ("--depth-scale", str(scale))
    code, out, err = run_cli("ingest", "rgbd", str(root / "rec"), "--out", str(tmp_path / "ds"), *extra)
    assert code == 0, err
    warned = [ln for ln in err.splitlines() if "is the depth scale right?" in ln]
    if word is None:   # the recording's own scale: no warning
        assert not warned
    else:
        assert len(warned) == 1 and f"marker depths are {word} a hand can be" in warned[0]
        assert f"this run used {scale}" in warned[0]


def test_simulator_sample_session_recovers_truth(run_cli, repo, tmp_path):
    """The committed simulated session (sample_data/, written by handpipe simulate with this renderer) against its truth."""
    rgbd, truth = repo / "sample_data" / "rgbd", repo / "sample_data" / "truth"
    if not (rgbd.is_dir() and (truth / "markers.parquet").exists() and (truth / "subjects.parquet").exists()):
        pytest.skip("sample_data/rgbd or its truth is absent (make sample-data)")
    code, _, err = run_cli("-q", "ingest", "rgbd", str(rgbd), "--out", str(tmp_path / "ds"))
    assert code == 0, err
    ft = io.read_table(tmp_path / "ds" / "fingertips")
    tm = pd.read_parquet(truth / "markers.parquet")
    tm = tm[tm["label"].str.endswith("_tip")].set_index(["subject", "frame", "label"])
    errs = []
    for f in FINGERS:
        t = tm.xs(f"{f}_tip", level="label")[["x_hand", "y_hand", "z_hand"]]
        m = ft.set_index(["subject", "frame"])[[f"{f}_tip_{a}" for a in "xyz"]].join(t, how="inner")
        errs.append(np.linalg.norm(m.iloc[:, :3].to_numpy(float) - m.iloc[:, 3:].to_numpy(float), axis=1))
    e = np.concatenate(errs) * 1000
    ok = np.isfinite(e)
    assert ok.sum() >= 50 and np.median(e[ok]) <= 3.5 and np.percentile(e[ok], 95) <= 8.0, (np.median(e[ok]), np.percentile(e[ok], 95))
    subj = io.read_table(tmp_path / "ds" / "subjects" / "subjects.parquet").set_index("subject")
    ts = pd.read_parquet(truth / "subjects.parquet").set_index("subject")
    for f in FINGERS:
        d = (subj[f"{f}_length_m"] - ts.loc[subj.index, f"{f}_length"]).abs()
        assert d.max() < 0.003, (f, d.max())


def test_image_paths_are_absolute_and_found_from_another_directory(run_cli, tmp_path, monkeypatch):
    """frames.color_path/depth_path do not depend on the ingest's working directory: ingest from one
    directory (relative PATH and --out, the dataset not below it), report from another — the images are found."""
    from rerun.chunk import RrdReader

    from handpipe.pipeline import paths as hp_paths

    work, other = tmp_path / "work", tmp_path / "other"
    rs.make_session(work / "rec" / "S2_t1", 2, seed=3)
    other.mkdir()
    monkeypatch.chdir(work)
    code, _, err = run_cli("-q", "ingest", "rgbd", "rec", "--out", "../elsewhere/ds", "--jobs", "1")
    assert code == 0, err
    monkeypatch.chdir(other)
    ds = Path("..") / "elsewhere" / "ds"
    frames = io.read_table(ds / "frames")
    for c in ("color_path", "depth_path"):
        paths = [Path(p) for p in frames[c]]
        assert all(p.is_absolute() and p.is_file() for p in paths), paths
        assert all(p.is_relative_to((work / "rec").resolve()) for p in paths)
        assert [hp_paths.resolve_image_path(str(p), hp_paths.image_bases(ds)) for p in paths] == paths
    code, _, err = run_cli("report", "--in", str(ds), "--no-html")
    assert code == 0, err
    assert "not found" not in err, err
    n_img = {}
    for ch in RrdReader(ds / "report" / "handpipe.rrd").store().stream():
        if ch.entity_path in ("/world/camera/image/rgb", "/world/camera/image/depth") and not ch.is_static:
            n_img[ch.entity_path] = n_img.get(ch.entity_path, 0) + ch.to_record_batch().num_rows
    assert n_img == {"/world/camera/image/rgb": len(frames), "/world/camera/image/depth": len(frames)}


def test_older_relative_image_paths_resolve_against_the_dataset_then_the_cwd(tmp_path, monkeypatch):
    from handpipe.pipeline import paths as hp_paths

    ds, cwd = tmp_path / "ds", tmp_path / "cwd"
    (ds / "img").mkdir(parents=True)
    (cwd / "img").mkdir(parents=True)
    (ds / "img" / "a.png").write_bytes(b"x")
    (cwd / "img" / "a.png").write_bytes(b"x")
    (cwd / "img" / "b.png").write_bytes(b"x")
    monkeypatch.chdir(cwd)
    bases = hp_paths.image_bases(ds)
    assert hp_paths.resolve_image_path("img/a.png", bases) == ds / "img" / "a.png"  # the dataset first
    assert hp_paths.resolve_image_path("img/b.png", bases).resolve() == (cwd / "img" / "b.png").resolve()
    assert hp_paths.resolve_image_path(str(cwd / "img" / "b.png"), bases) == cwd / "img" / "b.png"
    # the ingest ran in a parent folder of the dataset (the common old case)
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "c.png").write_bytes(b"x")
    assert hp_paths.resolve_image_path("rec/c.png", bases).resolve() == (tmp_path / "rec" / "c.png").resolve()
