"""handpipe simulate: determinism, glove truth recovery within the stated bound, RGB-D truth consistency."""
from __future__ import annotations

import csv
import hashlib
import json
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from handpipe.pipeline import io
from handpipe.pipeline.errors import InputError
from handpipe.pipeline.recordings import RecordingWriter
from handpipe.schemas import HUMAN24_JOINTS, WRIST_JOINTS
from handpipe.stages.simulate import run_simulation as _run_simulation

# the simulator writes RGB-D frames through the pipeline layer's writer (stages write no files of their own)
run_simulation = partial(_run_simulation, recording_writer=RecordingWriter)

GRASPS = "cylinder_d40:hold,sphere_d55:handle,hot_mug:drink"


def _tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def sim22(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim22")
    run_simulation(out, n_subjects=2, grasps=GRASPS, seed=11, rgbd=True, glove=22, rate=40.0, image_size="160x120")
    return out


def _recover(root: Path, row: dict, layout_name: str) -> np.ndarray:
    """What ingest glove computes, with the glove package's own readers, calibration and mapping."""
    from handpipe.stages.glove.calibration import load_calibration
    from handpipe.stages.glove.formats import read_graspdb, read_serial_capture
    from handpipe.stages.glove.layouts import load_layout
    from handpipe.stages.glove.mapping import load_mapping

    layout = load_layout(layout_name)
    path = root / "glove" / row["file"]
    if row["format"] == "graspdb":
        rec = read_graspdb(path)
        assert not rec.bad
        sensors = rec.values[:, layout.active_slots]
    else:
        rec = read_serial_capture(path)
        assert not rec.bad and rec.values.dtype == np.uint8
        sensors = load_calibration(root / "glove" / row["calibration"], layout).apply(rec.values)
    return load_mapping("default", layout).apply(sensors)


def _check_recovery(root: Path, layout_name: str) -> dict[str, float]:
    summary = json.loads((root / "simulation.json").read_text())
    truth = io.read_table(root / "truth" / "joints.parquet")
    rows = list(csv.DictReader(open(root / "glove" / "trials.csv")))
    assert {r["format"] for r in rows} == {"graspdb", "serial"}
    names = list(HUMAN24_JOINTS + WRIST_JOINTS)
    worst_ratio, sq, pred = 0.0, {}, {}
    for r in rows:
        got = _recover(root, r, layout_name)
        t = truth[truth.trial == r["trial"]].sort_values("frame")
        assert len(t) == len(got)
        ref = t[names].to_numpy()
        bound = summary["recovery"]["subjects"][r["subject"]]["bound_rad"]
        rms = summary["recovery"]["subjects"][r["subject"]]["rms_rad"]
        for j, n in enumerate(names):
            if n not in bound:  # estimated, not measured by this glove
                continue
            err = np.abs(got[:, j] - ref[:, j])
            worst_ratio = max(worst_ratio, float(err.max() / max(bound[n], 1e-12)) if bound[n] > 0 else float(err.max() > 1e-12))
            sq.setdefault(n, []).append(err ** 2)
            pred.setdefault(n, []).append(np.full(len(err), rms[n] ** 2))
    assert worst_ratio <= 1.0, f"recovered joints exceed the stated bound by x{worst_ratio:.2f}"
    # the RMS error is what the quantisation + noise model predicts (so the bound is not vacuous)
    ratios = {}
    for n in sq:
        p = np.sqrt(np.concatenate(pred[n]).mean())
        if p > 0:
            ratios[n] = float(np.sqrt(np.concatenate(sq[n]).mean()) / p)
    assert all(0.8 < v < 1.2 for v in ratios.values()), ratios
    return ratios


def test_glove_truth_recovered_within_bound_22(sim22):
    ratios = _check_recovery(sim22, "cyberglove22")
    assert len(ratios) >= 20


def test_glove_truth_recovered_within_bound_18(tmp_path):
    run_simulation(tmp_path, n_subjects=2, grasps="cylinder_d60:hold,pen:write", seed=5, rgbd=False, glove=18, rate=40.0)
    ratios = _check_recovery(tmp_path, "cyberglove18")
    assert "index_dip" not in ratios and "index_pip" in ratios
    assert not (tmp_path / "rgbd").exists() and not (tmp_path / "truth" / "markers.parquet").exists()


def test_same_seed_same_files_other_seed_other_files(sim22, tmp_path):
    # again, with the subjects in two fresh worker processes: the same bytes
    pooled = tmp_path / "pooled"
    run_simulation(pooled, n_subjects=2, grasps=GRASPS, seed=11, rgbd=True, glove=22, rate=40.0, image_size="160x120", jobs=2)
    a = _tree_hashes(sim22)
    assert _tree_hashes(pooled) == a and len(a) > 30
    other = tmp_path / "other"
    run_simulation(other, n_subjects=2, grasps=GRASPS, seed=12, rgbd=True, glove=22, rate=40.0, image_size="160x120")
    c = _tree_hashes(other)
    assert set(c) == set(a)
    assert sum(a[k] != c[k] for k in a) > 0.8 * len(a)


def test_layout_labels_and_truth_tables(sim22):
    from handpipe.stages.glove.formats import read_graspdb_annotations

    rows = list(csv.DictReader(open(sim22 / "glove" / "trials.csv")))
    assert len(rows) == 6 and {r["subject"] for r in rows} == {"S1", "S2"}
    g = next(r for r in rows if r["format"] == "graspdb")
    ann = read_graspdb_annotations(sim22 / "glove" / g["file"].replace(".txt", "_annot-.txt"))
    assert [a[2] for a in ann] == ["rest", "open", "close", "hold", "release"]
    truth = io.read_table(sim22 / "truth" / "joints.parquet")
    t = truth[truth.trial == g["trial"]]
    assert ann[-1][1] == len(t) and (t.phase == "open").sum() == ann[1][1] - ann[1][0] + 1
    # host-stamped text logs jitter (never assume a rate); the serial glove clock is regular
    dt = np.diff(t.sort_values("frame").t.to_numpy())
    assert 0 < dt.std() < 1e-3 and abs(dt.mean() - 1 / 40) < 1e-4
    s_trial = next(r for r in rows if r["format"] == "serial")["trial"]
    ds = np.diff(truth[truth.trial == s_trial].sort_values("frame").t.to_numpy())
    assert np.allclose(ds, 1 / 40, atol=1e-12)
    grasps = io.read_table(sim22 / "truth" / "grasps.parquet")
    assert set(grasps.family) == {"prismatic_power", "circular_precision", "prismatic_precision"}
    assert set(grasps.site[grasps.object == "hot_mug"]) == {"handle"}
    subj = io.read_table(sim22 / "truth" / "subjects.parquet")
    assert subj.set_index("subject").loc["S1", "index_length"] == pytest.approx(0.165)
    for name in ("rgbd_frames", "palm_pose", "markers"):
        assert len(io.read_table(sim22 / "truth" / f"{name}.parquet")) > 0


def test_rgbd_frames_match_their_truth(sim22):
    from handpipe.stages.rgbd.frames import read_pair, read_recording
    from handpipe.stages.rgbd.palm import quaternion_to_rotation

    rec = read_recording(sim22 / "rgbd" / "su01")
    assert rec.intrinsics.width == 160 and rec.intrinsics.depth_scale == 1000.0
    assert int(rec.frames["open_hand"].sum()) == 1 and len(rec.frames) == 4
    o3d = json.loads((sim22 / "rgbd" / "su01" / "camera_intrinsic.json").read_text())
    assert o3d["intrinsic_matrix"][0] == pytest.approx(rec.intrinsics.fx)
    markers = io.read_table(sim22 / "truth" / "markers.parquet")
    poses = io.read_table(sim22 / "truth" / "palm_pose.parquet")
    m = markers[markers.recording == "rgbd/su01"]
    checked = 0
    for _, fr in rec.frames.iterrows():
        bgr, depth = read_pair(fr["color"], fr["depth"])
        mf = m[m.frame == fr["frame"]]
        # hand-frame and camera-frame truth agree through the palm pose
        p = poses[(poses.recording == "rgbd/su01") & (poses.frame == fr["frame"])].iloc[0]
        R = quaternion_to_rotation(np.array([p.qw, p.qx, p.qy, p.qz]))
        cam = mf[["x_cam", "y_cam", "z_cam"]].to_numpy()
        hand = mf[["x_hand", "y_hand", "z_hand"]].to_numpy()
        assert np.allclose(hand @ R.T + [p.tx, p.ty, p.tz], cam, atol=1e-9)
        # a visible fingertip marker shows its own colour, and depth near the sphere's front surface
        for _, mk in mf[(mf.kind == "fingertip") & (mf.visible > 0.6) & mf.in_image].iterrows():
            u, v = int(round(mk.u)), int(round(mk.v))
            z = depth[v - 1:v + 2, u - 1:u + 2].astype(float) / 1000.0
            z = z[z > 0]
            if len(z):
                assert np.median(z) == pytest.approx(mk.z_cam - 0.009, abs=0.006)
                checked += 1
    assert checked >= 5  # the open-hand frame shows all five fingertips
    open_hand = m[(m.frame == 0) & (m.kind == "fingertip")]
    assert (open_hand.visible > 0.5).all()


def test_bad_options_leave_nothing(tmp_path):
    out = tmp_path / "o"
    with pytest.raises(InputError, match="--glove"):
        run_simulation(out, glove=20)
    with pytest.raises(InputError, match="teapot"):
        run_simulation(out, grasps="teapot")
    with pytest.raises(InputError, match="image-size"):
        run_simulation(out, image_size="1920x1080")
    (tmp_path / "f").write_text("x")
    with pytest.raises(InputError, match="found a file"):
        run_simulation(tmp_path / "f")
    assert not out.exists() or not any(out.iterdir())


def test_failure_midway_keeps_the_previous_session(sim22, tmp_path, monkeypatch):
    import shutil

    from handpipe.stages.glove import formats

    out = tmp_path / "copy"
    shutil.copytree(sim22, out)
    before = _tree_hashes(out)

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(formats, "write_serial_capture", boom)
    with pytest.raises(OSError):
        run_simulation(out, n_subjects=2, grasps=GRASPS, seed=99, rgbd=False, glove=22, rate=40.0)
    assert _tree_hashes(out) == before
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_cli_simulate(run_cli, tmp_path):

    code, out, err = run_cli("simulate", "--out", str(tmp_path), "--subjects", "1", "--grasps", "pen", "--no-rgbd", "--rate", "30")
    assert code == 0, err
    assert "1 subjects, 1 trials" in out
    code, out, err = run_cli("simulate", "--out", str(tmp_path), "--glove", "19")
    assert code == 1 and "shipped glove layout (18 or 22), found 19" in (out + err)
    # into a dataset (ingest's output): refused, nothing written into it
    ds = tmp_path / "ds"
    assert run_cli("-q", "ingest", "glove", str(tmp_path / "glove"), "--out", str(ds))[0] == 0
    before = sorted(p.name for p in ds.iterdir())
    code, out, err = run_cli("simulate", "--out", str(ds), "--subjects", "1", "--grasps", "pen", "--no-rgbd")
    assert code == 1 and f"--out {ds}: expected a folder for the simulated raw recordings, found a handpipe dataset" in err
    assert sorted(p.name for p in ds.iterdir()) == before


@pytest.mark.parametrize("glove", [22, 18])
def test_simulate_then_ingest_glove_recovers_truth(run_cli, tmp_path, glove):
    """The contract of the issue: simulate -> handpipe ingest glove gives back the true joint angles within the bound."""

    sim = tmp_path / "sim"
    run_simulation(sim, n_subjects=2, grasps="cylinder_d60:hold,sphere_d30:handle", seed=21, rgbd=False, glove=glove, rate=40.0)
    code, out, err = run_cli("ingest", "glove", str(sim / "glove"), "--out", str(tmp_path / "ds"))
    assert code == 0, out + err
    got = io.read_table(tmp_path / "ds" / "glove")
    truth = io.read_table(sim / "truth" / "joints.parquet")
    m = got.merge(truth, on=["subject", "trial", "frame"], suffixes=("", "_true"))
    assert len(m) == len(truth) == len(got)
    assert np.allclose(m["t"], m["t_true"], atol=1e-6)
    assert (m["phase"] == m["phase_true"]).all() and (m["grasp"] == m["grasp_true"]).all()
    summary = json.loads((sim / "simulation.json").read_text())
    n_checked = 0
    for subject, g in m.groupby("subject"):
        bound = summary["recovery"]["subjects"][subject]["bound_rad"]
        for j, b in bound.items():
            assert np.abs(g[j] - g[f"{j}_true"]).max() <= b + 1e-12, (subject, j)
            n_checked += 1
        est = set(str(g["estimated"].iloc[0]).split(","))
        assert set(HUMAN24_JOINTS + WRIST_JOINTS) - set(bound) <= est | {"middle_mcp_aa"}
    assert n_checked == 2 * (24 if glove == 22 else 20)  # 26 outputs minus the estimated CMC (and DIP) joints


def test_committed_sample_data_meets_the_issue(repo):
    """sample_data/: ≥ 5 subjects × ≥ 12 grasps spanning the five families, both glove formats, RGB-D frames
    (open hand + each grasp, ≤ 640 × 480), ≤ 20 MB, made by make_sample_data.py's arguments."""
    import sys

    from handpipe.schemas import GRASP_FAMILIES

    sd = repo / "sample_data"
    summary = json.loads((sd / "simulation.json").read_text())
    sys.path.insert(0, str(sd))
    try:
        import make_sample_data as msd
    finally:
        sys.path.remove(str(sd))
    args = dict(zip(msd.ARGS[::2], msd.ARGS[1::2]))
    p = summary["parameters"]
    assert (p["subjects"], p["seed"], p["rate_hz"], p["faults"]) == (
        int(args["--subjects"]), int(args["--seed"]), float(args["--rate"]), float(args["--faults"]))
    size = sum((sd / k).stat().st_size for k in msd.tree(sd))
    assert size <= msd.BUDGET_BYTES
    grasps = io.read_table(sd / "truth" / "grasps.parquet")
    assert grasps.subject.nunique() >= 5 and grasps.groupby("subject").size().min() >= 12
    assert set(grasps.family.dropna()) == set(GRASP_FAMILIES)
    rows = list(csv.DictReader(open(sd / "glove" / "trials.csv")))
    assert {r["format"] for r in rows} == {"graspdb", "serial"} and len(rows) == len(grasps)
    for r in rows:
        assert (sd / "glove" / r["file"]).is_file()
    frames = io.read_table(sd / "truth" / "rgbd_frames.parquet")
    assert (frames.groupby("subject").kind.apply(lambda k: (k == "open_hand").sum()) == 1).all()
    assert len(frames) == len(grasps) + grasps.subject.nunique()
    w, h = p["image_size"]
    assert w <= 640 and h <= 480


def test_ingest_glove_of_sample_data_recovers_truth(run_cli, repo, tmp_path):

    sd = repo / "sample_data"
    code, out, err = run_cli("--quiet", "ingest", "glove", str(sd / "glove"), "--out", str(tmp_path))
    assert code == 0, out + err
    got = io.read_table(tmp_path / "glove")
    truth = io.read_table(sd / "truth" / "joints.parquet")
    m = got.merge(truth, on=["subject", "trial", "frame"], suffixes=("", "_true"))
    n_bad = int(truth.fault.notna().sum())
    assert len(m) == len(truth) - n_bad and m.fault.isna().all()
    assert len(io.read_table(tmp_path / "quarantine" / "glove.parquet")) == n_bad
    summary = json.loads((sd / "simulation.json").read_text())
    for subject, g in m.groupby("subject"):
        for j, b in summary["recovery"]["subjects"][subject]["bound_rad"].items():
            assert np.abs(g[j] - g[f"{j}_true"]).max() <= b + 1e-12, (subject, j)


def test_simulate_then_ingest_rgbd_matches_truth(run_cli, tmp_path):
    """Integration with the RGB-D stage: what ingest rgbd measures on simulated frames agrees with the truth
    (generous bounds: the RGB-D stage's own tests own its accuracy targets)."""

    from handpipe.stages.rgbd.palm import quaternion_to_rotation, rotation_angle

    sim = tmp_path / "sim"
    run_simulation(sim, n_subjects=2, grasps="cylinder_d60:hold,sphere_d55:handle,pen:write,box_medium:hold",
                   seed=4, rgbd=True, glove=22, rate=30.0)
    code, out, err = run_cli("--quiet", "ingest", "rgbd", str(sim / "rgbd"), "--out", str(tmp_path / "ds"))
    assert code == 0, out + err
    subj = io.read_table(tmp_path / "ds" / "subjects" / "subjects.parquet").merge(
        io.read_table(sim / "truth" / "subjects.parquet"), on="subject")
    for f in ("thumb", "index", "middle", "ring", "little"):
        assert np.abs(subj[f"{f}_length_m"] - subj[f"{f}_length"]).max() < 0.005, f
    pose = io.read_table(tmp_path / "ds" / "palm_pose").merge(io.read_table(sim / "truth" / "palm_pose.parquet"),
                                                              on=["subject", "frame"], suffixes=("", "_t"))
    pose = pose[np.isfinite(pose.qw)]
    assert len(pose) >= 8
    # ingest reports camera -> hand; the truth is hand -> camera
    R = quaternion_to_rotation(pose[["qw", "qx", "qy", "qz"]].to_numpy())
    Rt = quaternion_to_rotation(pose[["qw_t", "qx_t", "qy_t", "qz_t"]].to_numpy())
    assert np.median(np.rad2deg(rotation_angle(R, np.transpose(Rt, (0, 2, 1))))) < 5.0
    tips = io.read_table(tmp_path / "ds" / "fingertips")
    truth = io.read_table(sim / "truth" / "markers.parquet")
    errs = []
    for f in ("thumb", "index", "middle", "ring", "little"):
        m = tips.merge(truth[truth.label == f"{f}_tip"], on=["subject", "frame"])
        e = np.linalg.norm(m[[f"{f}_tip_x", f"{f}_tip_y", f"{f}_tip_z"]].to_numpy() - m[["x_hand", "y_hand", "z_hand"]].to_numpy(), axis=1)
        errs.append(e[np.isfinite(e)])
    e = np.concatenate(errs)
    assert len(e) >= 10 and np.median(e) < 0.005


def test_faults_are_exactly_what_ingest_quarantines(run_cli, tmp_path):
    """--faults corrupts glove rows as real links do; ingest must quarantine exactly those and recover the rest."""

    sim = tmp_path / "sim"
    run_simulation(sim, n_subjects=2, grasps="cylinder_d40,pen,sphere_d55", seed=8, rgbd=False, rate=40.0, faults=0.01)
    truth = io.read_table(sim / "truth" / "joints.parquet")
    faulty = truth[truth.fault.notna()]
    assert set(faulty.fault) == {"truncated_line", "garbled_value", "dropped_byte", "bad_terminator"}
    code, out, err = run_cli("--quiet", "ingest", "glove", str(sim / "glove"), "--out", str(tmp_path / "ds"),
                             "--max-bad-fraction", "0.05")
    assert code == 0, out + err
    q = io.read_table(tmp_path / "ds" / "quarantine" / "glove.parquet")
    q["trial"] = [Path(s).name.rsplit(".", 1)[0] for s in q.source]
    # text lines and serial records are both numbered from 1 = frame 0 (no header lines)
    got = sorted(zip(q.trial, q.line - 1))
    want = sorted(zip(faulty.trial, faulty.frame))
    assert got == want
    rows = io.read_table(tmp_path / "ds" / "glove").merge(truth, on=["subject", "trial", "frame"], suffixes=("", "_true"))
    assert len(rows) == len(truth) - len(faulty) and rows.fault.isna().all()
    summary = json.loads((sim / "simulation.json").read_text())
    assert summary["counts"]["corrupted_glove_rows"] == len(faulty)
    for subject, g in rows.groupby("subject"):
        for j, b in summary["recovery"]["subjects"][subject]["bound_rad"].items():
            assert np.abs(g[j] - g[f"{j}_true"]).max() <= b + 1e-12, (subject, j)
