"""handpipe report: the .rrd read back with Rerun's own reader, the HTML report with its figures."""
from __future__ import annotations

import re
import shutil
import subprocess
from collections import defaultdict
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from handpipe.pipeline import io
from handpipe.schemas import HUMAN24_JOINTS, WRIST_JOINTS, list_table_schemas
from handpipe.stages import report_html, viz_rerun
from handpipe.stages.handmodel import load_hand

# the RGB-D table schemas belong to the RGB-D ingest; skip its report tests while they are absent
needs_rgbd = pytest.mark.skipif(not {"frames", "markers", "palm_pose", "fingertips", "subjects"} <= set(list_table_schemas()),
                                reason="RGB-D table schemas not installed")
CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)


# --- synthetic data conforming to the table schemas ----------------------------------------------
@pytest.fixture
def glove_df(glove_rows):
    """``glove_df(seed=0)``: two subjects, three trials of different lengths and rates, reach/grasp/release phases."""
    def make(seed: int = 0) -> pd.DataFrame:
        hand = load_hand("human24")
        rng = np.random.default_rng(seed)
        parts = []
        for subject, trial, n, rate, grasp in (("S01", "t1", 90, 60.0, "circular_power"),
                                               ("S01", "t2", 60, 60.0, "prismatic_precision"),
                                               ("S02", "t1", 75, 33.0, "circular_power")):
            q = hand.random_q(n, rng)
            wrist = rng.normal(scale=0.1, size=(len(WRIST_JOINTS), n)).T
            i = np.arange(n)
            parts.append(glove_rows(q, subject=subject, trial=trial, t=2.0 + i / rate,  # a clock that does not start at 0
                                    grasp=grasp, object="mug", wrist=wrist,
                                    phase=np.where(i < n // 3, "reach", np.where(i < 2 * n // 3, "grasp", "release"))))
        return pd.concat(parts, ignore_index=True)
    return make

def quarantine_df() -> pd.DataFrame:
    return pd.DataFrame({"source": ["a.txt", "a.txt", "b.txt"], "line": [3, 9, 2],
                         "reason": ["expected 23 angles, found 22", "expected 23 angles, found 21",
                                    "expected a number, found 'x'"], "content": ["", "", ""]})


def synergy_tables(glove: pd.DataFrame, k: int = 3) -> dict[str, pd.DataFrame]:
    """synergies / synergy_ranges / joint_ranking tables of a covariance PCA, computed here with numpy."""
    X = glove[list(HUMAN24_JOINTS)].to_numpy(dtype=float)
    mu = X.mean(0)
    w, V = np.linalg.eigh(np.cov(X.T))
    order = np.argsort(w)[::-1]
    w, V = np.clip(w[order], 0, None), V[:, order]
    J = len(HUMAN24_JOINTS)
    evr = w / w.sum()
    syn = pd.DataFrame({
        "component": np.repeat(np.arange(1, J + 1), J), "joint": np.tile(HUMAN24_JOINTS, J),
        "loading": V.T.reshape(-1), "explained_variance_ratio": np.repeat(evr, J),
        "cumulative_explained_variance_ratio": np.repeat(np.cumsum(evr), J), "eigenvalue": np.repeat(w, J),
        "kept": np.repeat(np.arange(1, J + 1) <= k, J), "mean": np.tile(mu, J), "scale": 1.0,
    })
    nan = np.full(k, np.nan)
    ranges = pd.DataFrame({"component": np.arange(1, k + 1), "alpha_min_limits": -0.5 * np.arange(1, k + 1),
                           "alpha_max_limits": 0.5 * np.arange(1, k + 1), "alpha_min_polytope": nan,
                           "alpha_max_polytope": nan, "limiting_joint_min": [None] * k, "limiting_joint_max": [None] * k,
                           "alpha_min_data": nan, "alpha_max_data": nan})
    imp = np.abs(V[:, :5]) @ (w[:5] / w[:5].sum())
    rank = np.empty(J, dtype=np.int64)
    rank[np.argsort(-imp, kind="stable")] = np.arange(1, J + 1)
    rk = pd.DataFrame({"joint": HUMAN24_JOINTS, "importance": imp, "rank": rank, "method": "loading", "n_components": 5})
    alpha = (X - mu) @ V[:, :k]
    wts = glove[["subject", "session", "trial", "frame", "t", "grasp", "object", "phase"]].copy()
    wts.insert(0, "row", np.arange(len(glove)))
    wts["group"] = None
    wts["n_frames"] = 1
    wts["n_subjects"] = 1
    err = X - (mu + alpha @ V[:, :k].T)
    wts["reconstruction_rms"] = np.sqrt((err ** 2).mean(1))
    wts["reconstruction_max"] = np.abs(err).max(1)
    for i in range(k):
        wts[f"alpha_{i + 1}"] = alpha[:, i]
    return {"synergies": syn, "synergy_ranges": ranges, "joint_ranking": rk, "synergy_weights": wts, "shm": shm_df()}


def shm_df() -> pd.DataFrame:
    """Errors falling with k, per grasp family, plus Cobos Table III models."""
    rows = []
    for scope in ("all", "circular_power", "prismatic_precision"):
        for k in range(1, 25):
            e = 0.2 * (1 - k / 24) + (0.01 if scope != "all" else 0)
            rows.append(dict(model=f"k{k}", k=k, selection="ranking", independent="a", dependent="b", intended_for="",
                             scope=scope, n_frames=100, rms_joint_error=e, rms_dependent_error=e, max_joint_error=2 * e,
                             rms_fingertip_error=e / 10, max_fingertip_error=e / 5, n_fingertip_frames=20, cv="5-fold"))
    for k in range(9, 15):
        rows.append(dict(model=f"SHM{k}", k=k, selection="cobos_table_iii", independent="a", dependent="b",
                         intended_for="all", scope="all", n_frames=100, rms_joint_error=0.1, rms_dependent_error=0.1,
                         max_joint_error=0.2, rms_fingertip_error=None, max_fingertip_error=None, n_fingertip_frames=0, cv="5-fold"))
    return pd.DataFrame(rows)


def write_fit(root: Path, fit: str, tabs: dict[str, pd.DataFrame]) -> None:
    for name, df in tabs.items():
        io.write_table(root / "synergies" / fit / f"{name}.parquet", df, name)


def write_glove_dataset(root: Path, glove: pd.DataFrame) -> Path:
    io.write_table(root / "glove", glove, "glove")
    io.write_table(root / "quarantine" / "glove.parquet", quarantine_df(), "quarantine")
    return root


def rgbd_tables(root: Path, n: int = 4) -> dict[str, pd.DataFrame]:
    """One RGB-D trial of n frames (PNG files under root/rgbd), markers, palm poses and fingertips."""
    import cv2

    from handpipe.schemas import load_table_schema

    rng = np.random.default_rng(1)
    img_dir = root / "rgbd" / "r1"
    img_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(n):
        c = (rng.random((48, 64, 3)) * 255).astype(np.uint8)
        d = np.full((48, 64), 500 + 10 * i, np.uint16)  # 0.5 m + 1 cm per frame (depth_scale 1000)
        cv2.imwrite(str(img_dir / f"color_{i}.png"), c)
        cv2.imwrite(str(img_dir / f"depth_{i}.png"), d)
        rows.append(dict(subject="S01", session="1", trial="rgbd1", frame=i, sample=i, t=0.5 * i, grasp="circular_power",
                         object="mug", open_hand=i == 0, format="handpipe", color_path=f"rgbd/r1/color_{i}.png",
                         depth_path=f"rgbd/r1/depth_{i}.png", fx=60.0, fy=60.0, cx=32.0, cy=24.0, depth_scale=1000.0,
                         width=64, height=48))
    frames = pd.DataFrame(rows)
    labels = [f"{f}_tip" for f in ("thumb", "index", "middle", "ring", "little")] + [f"panel_{k}" for k in range(1, 6)]
    mk = []
    for i in range(n):
        for j, lab in enumerate(labels):
            missing = (i == 1 and lab == "ring_tip")  # one marker not found in frame 1
            mk.append(dict(subject="S01", session="1", trial="rgbd1", frame=i, sample=i, label=lab,
                           source="none" if missing else "detect", status="no_depth" if missing else ("low_confidence" if j == 9 else "ok"),
                           u=np.nan if missing else 10.0 + 4 * j, v=np.nan if missing else 20.0,
                           depth=np.nan if missing else 0.5, x=np.nan if missing else 0.01 * j, y=np.nan if missing else 0.0,
                           z=np.nan if missing else 0.5, confidence=0.0 if missing else 0.9, area_px=np.nan if missing else 30.0))
    markers = pd.DataFrame(mk)
    th = np.linspace(0, 0.3, n)  # hand rotating about the camera z axis, 0.5 m ahead
    palm = pd.DataFrame(dict(subject="S01", session="1", trial="rgbd1", frame=np.arange(n), sample=np.arange(n),
                             qw=np.cos(th / 2), qx=0.0, qy=0.0, qz=np.sin(th / 2), tx=0.0, ty=0.0, tz=-0.5,
                             residual_m=0.001, n_points=5, method="rigid", status="ok"))
    palm.loc[n - 1, ["qw", "qx", "qy", "qz", "tx", "ty", "tz"]] = np.nan
    palm.loc[n - 1, "status"] = "too_few_points"
    hand = load_hand("human24")
    q = hand.random_q(n, rng)
    tips = hand.fingertips(q)
    ft = frames[["subject", "session", "trial", "frame", "sample", "t", "grasp", "object", "open_hand"]].copy()
    for k, f in enumerate(hand.fingers):
        for a, ax in enumerate("xyz"):
            ft[f"{f}_tip_{ax}"] = tips[:, k, a]
        ft[f"{f}_tip_conf"] = 0.9
    ft.loc[1, ["ring_tip_x", "ring_tip_y", "ring_tip_z"]] = np.nan
    ft["palm_residual_m"] = 0.001
    sub = {"subject": ["S01"], "calibrated": [True], "hand_model": ["human24"], "open_hand_trial": ["rgbd1"],
           "open_hand_frames": [1], "calib_residual_m": [0.002]}
    for f, L in zip(hand.fingers, (0.115, 0.165, 0.170, 0.160, 0.140)):
        sub[f"{f}_length_m"] = [L]
    for c in ("mount_qw", "mount_qx", "mount_qy", "mount_qz", "mount_tx", "mount_ty", "mount_tz"):
        sub[c] = [1.0 if c == "mount_qw" else 0.0]
    subjects = pd.DataFrame(sub)[load_table_schema("subjects").column_names]
    return {"frames": frames, "markers": markers, "palm_pose": palm, "fingertips": ft, "subjects": subjects}


def write_tables(root: Path, tabs: dict[str, pd.DataFrame]) -> None:
    from handpipe.pipeline import catalog

    for name, df in tabs.items():
        io.write_table(root / catalog.TABLES[name].path, df, catalog.TABLES[name].schema)


# --- reading a recording back -------------------------------------------------------------------
def read_rrd(path: Path) -> dict[str, list]:
    """entity path → list of (is_static, record batch), from Rerun's own RRD reader."""
    out: dict[str, list] = defaultdict(list)
    for ch in RrdReader(path).store().stream():
        out[ch.entity_path].append((ch.is_static, ch.to_record_batch()))
    return out


def frames_of(chunks: list, timeline: str = "frame") -> np.ndarray:
    vals = [rb.column(timeline).to_numpy() for static, rb in chunks
            if not static and timeline in rb.schema.names and "Clear:is_recursive" not in rb.schema.names]
    return np.sort(np.concatenate(vals)) if vals else np.array([], dtype=np.int64)


def blueprint_views(path: Path) -> set[tuple[str, str]]:
    """(view class, origin) of every view in the recording's blueprint store."""
    r = RrdReader(path)
    out = set()
    for ch in r.store(store=r.blueprints()[0]).stream():
        rb = ch.to_record_batch()
        if ch.entity_path.startswith("/view/") and "ViewBlueprint:class_identifier" in rb.schema.names:
            out.add((rb.column("ViewBlueprint:class_identifier")[0].as_py()[0],
                     rb.column("ViewBlueprint:space_origin")[0].as_py()[0]))
    return out


def batch(chunks: list, column: str):
    """The (single) temporal record batch of an entity holding ``column``."""
    found = [rb for static, rb in chunks if not static and column in rb.schema.names]
    assert len(found) == 1, f"expected one chunk with {column}, found {len(found)}"
    return found[0]


def log_to_file(path: Path, tables, **kw) -> viz_rerun.LogResult:
    rec = rr.RecordingStream("handpipe", recording_id="test")
    rec.save(path)
    res = viz_rerun.log_dataset(rec, tables, load_hand=load_hand, **kw)
    rec.send_blueprint(viz_rerun.make_blueprint(res))
    rec.flush()
    rec.disconnect()
    return res


# --- tests --------------------------------------------------------------------------------------
def test_trial_index_lays_trials_end_to_end(glove_df):
    g = glove_df()
    idx = viz_rerun.build_trial_index({"glove": g})
    assert idx.n_frames == len(g) == 225
    gf, gt, ok = idx.locate(g)
    assert ok.all() and len(np.unique(gf)) == len(g) and gf.min() == 0 and gf.max() == len(g) - 1
    # time starts at 0, is strictly increasing across trials, and each trial keeps its own rate
    order = np.argsort(gf)
    assert gt[order][0] == 0 and np.all(np.diff(gt[order]) > 0)
    t2 = gt[(g["subject"] == "S02").to_numpy()]
    assert np.allclose(np.diff(t2), 1 / 33.0)
    # the gap between trials is TRIAL_GAP_S on top of the last frame's time
    s01t1 = gt[((g["subject"] == "S01") & (g["trial"] == "t1")).to_numpy()]
    s01t2 = gt[((g["subject"] == "S01") & (g["trial"] == "t2")).to_numpy()]
    assert s01t2.min() == pytest.approx(s01t1.max() + viz_rerun.TRIAL_GAP_S)


def test_rrd_has_entities_and_frame_counts(glove_df, tmp_path):
    g = glove_df()
    fits = {"glove": synergy_tables(g)}
    res = log_to_file(tmp_path / "r.rrd", {"glove": g}, fits=fits)
    ch = read_rrd(tmp_path / "r.rrd")
    for f in ("thumb", "index", "middle", "ring", "little"):
        assert len(frames_of(ch[f"/plots/glove/{f}"])) == len(g)
        # the human skeleton: one strip per frame, all frames, through FK of the glove angles
        fr = frames_of(ch[f"/world/hand/human/{f}"])
        assert np.array_equal(fr, np.arange(len(g)))
    assert len(frames_of(ch["/plots/glove/wrist"])) == len(g)
    # both timelines on the series
    assert len(frames_of(ch["/plots/glove/index"], "time")) == len(g)
    # phases: 3 per trial, 3 trials; trials: 3
    assert len(frames_of(ch["/plots/phase"])) == 9
    assert len(frames_of(ch["/plots/trial"])) == 3
    # static things are logged once and are static
    assert all(static for static, _ in ch["/synergies/glove/scree"])
    assert all(static for static, _ in ch["/world"])
    # sweeps of the 3 kept synergies on their own timeline
    for k in (1, 2, 3):
        assert len(frames_of(ch[f"/synergies/glove/sweep/synergy{k}/index"], "sweep")) == viz_rerun.SWEEP_STEPS
    assert "/synergies/glove/sweep/synergy4/index" not in ch
    assert "/synergies/glove/ranking/loading" in ch and "/synergies/glove/loadings" in ch
    assert set(res.views) == {"trial", "synergies glove", "ranking + SHM glove"}
    # the blueprint is in the file too: its views point at the logged entities
    views = blueprint_views(tmp_path / "r.rrd")
    assert ("3D", "world") in views and ("TimeSeries", "plots/glove/thumb") in views
    assert ("3D", "synergies/glove/sweep") in views and ("BarChart", "synergies/glove/scree") in views
    assert ("Tensor", "synergies/glove/loadings") in views and ("StateTimeline", "plots") in views
    assert ("BarChart", "synergies/glove/shm/ranking") in views


def test_rrd_values_are_degrees_and_fk(glove_df, tmp_path):
    g = glove_df()
    log_to_file(tmp_path / "r.rrd", {"glove": g})
    ch = read_rrd(tmp_path / "r.rrd")
    # index series: first frame's values equal the glove angles in degrees
    rb = batch(ch["/plots/glove/index"], "Scalars:scalars")
    first = np.asarray(rb.column("Scalars:scalars")[0].as_py())
    cols = [j for j in HUMAN24_JOINTS if j.startswith("index_")]
    assert np.allclose(first, np.degrees(g.loc[0, cols].to_numpy(dtype=float)))
    # fingertip points equal FK of the glove angles (m)
    hand = load_hand("human24")
    tips = hand.fingertips(g[list(hand.joint_names)].to_numpy(dtype=float)[:1])[0]
    rb = batch(ch["/world/hand/human/fingertips"], "Points3D:positions")
    logged = np.asarray(rb.column("Points3D:positions")[0].as_py())
    assert np.allclose(logged, tips, atol=1e-6)


def test_synergy_sweep_spans_the_range(glove_df, tmp_path):
    g = glove_df()
    tabs = synergy_tables(g)
    log_to_file(tmp_path / "r.rrd", {"glove": g}, fits={"glove": tabs})
    ch = read_rrd(tmp_path / "r.rrd")
    rb = batch(ch["/synergies/glove/sweep/synergy2/alpha"], "Scalars:scalars")
    a = np.array([v[0] for v in rb.column("Scalars:scalars").to_pylist()])
    assert a[0] == pytest.approx(-1.0) and a[-1] == pytest.approx(1.0) and np.all(np.diff(a) > 0)


def test_html_report_has_figures(glove_df, tmp_path):
    g = glove_df()
    summary = {"dataset": "x", "tables": {"glove": len(g)}, "missing": ["frames"], "runs": []}
    files, sections = report_html.build_report(summary, {"glove": g, "glove_quarantine": quarantine_df()},
                                               fits={"glove": synergy_tables(g)})
    html = files["index.html"].decode()
    imgs = re.findall(r'<img src="([^"]+)"', html)
    assert {"figures/glove_ranges.png", "figures/scree_glove.png", "figures/loadings_glove.png",
            "figures/ranking_glove_loading.png"} <= set(imgs)
    for i in imgs:
        assert files[i][:8] == b"\x89PNG\r\n\x1a\n"
    assert len(re.findall("<figcaption>", html)) == len(imgs)
    assert "http://" not in html and "https://" not in html, "no network resources"
    # the card counts subjects, trials, quarantined rows grouped by reason
    assert re.search(r"<td>subjects</td><td>2</td>", html) and re.search(r"<td>trials \(glove\)</td><td>3</td>", html)
    card = report_html.dataset_card(summary, {"glove": g, "glove_quarantine": quarantine_df()})
    assert card["quarantined_rows"] == {"glove": 3}
    assert {(k, n) for _, n, k, _ in card["quarantine"]} == {("expected # angles, found #", 2), ("expected a number, found '…'", 1)}
    # a missing table is said to be missing, with the command that makes it
    assert "handpipe fit synergies" not in html  # the fit is present
    (no_fit,) = report_html.synergy_sections({})
    assert "handpipe fit synergies" in no_fit.missing and not no_fit.figures


def test_cli_report_writes_rrd_and_html(glove_df, run_cli, tmp_path):
    g = glove_df()
    ds = write_glove_dataset(tmp_path / "ds", g)
    code, out, err = run_cli("report", "--in", str(ds))
    assert code == 0, err
    rrd = ds / "report" / "handpipe.rrd"
    assert f"rerun {rrd}" in out and "index.html" in out
    ch = read_rrd(rrd)
    assert len(frames_of(ch["/plots/glove/middle"])) == len(g)
    html = (ds / "report" / "html" / "index.html").read_text()
    for src in re.findall(r'<img src="([^"]+)"', html):
        assert (ds / "report" / "html" / src).is_file()
    assert "missing" in err  # missing tables are listed, not an error
    assert not list((ds / "report").glob(".*tmp*")), "no temporary files left"
    # the card sub-command still works next to the group's own options
    code, out, err = run_cli("report", "card", "--in", str(ds))
    assert code == 0 and "glove" in out


def test_cli_report_selects_subject_and_trial(glove_df, run_cli, tmp_path):
    g = glove_df()
    ds = write_glove_dataset(tmp_path / "ds", g)
    rrd = tmp_path / "sel.rrd"
    code, out, err = run_cli("report", "--in", str(ds), "--save", str(rrd), "--no-html", "--subject", "S01", "--trial", "t2")
    assert code == 0, err
    ch = read_rrd(rrd)
    assert len(frames_of(ch["/plots/glove/ring"])) == 60
    assert not (ds / "report" / "html").exists()
    code, out, err = run_cli("report", "--in", str(ds), "--save", str(rrd), "--subject", "S09")
    assert code == 1 and "S09" in out + err


def test_cli_report_errors_are_one_line(glove_df, run_cli, tmp_path):
    code, out, err = run_cli("report", "--in", str(tmp_path / "nope"))
    assert code == 1 and "expected a handpipe dataset directory" in out + err
    ds = write_glove_dataset(tmp_path / "ds", glove_df())
    code, out, err = run_cli("report", "--in", str(ds), "--save", str(tmp_path / "x.txt"))
    assert code == 1 and ".rrd" in out + err
    code, out, err = run_cli("report", "--in", str(ds), "--robot", "dexmart")
    assert code == 1 and "dexmart" in out + err
    # an output path that is a file where a directory must be (or the reverse): refused before anything is written
    (tmp_path / "afile").write_text("x")
    for args, msg in [(("--html", str(tmp_path / "afile")), "--html {p}/afile: expected a directory, found a file"),
                      (("--save", str(tmp_path / "afile" / "x.rrd")), "expected {p}/afile to be a directory, found a file"),
                      (("--save", str(tmp_path / "d.rrd")), "--save {p}/d.rrd: expected a file name, found a directory")]:
        (tmp_path / "d.rrd").mkdir(exist_ok=True)
        code, out, err = run_cli("report", "--in", str(ds), *args)
        assert code == 1 and msg.format(p=tmp_path) in err and len(err.strip().splitlines()) == 1, err
        assert ".tmp" not in err and not (ds / "report").exists()


def test_cli_report_on_an_empty_dataset(run_cli, tmp_path):
    ds = tmp_path / "empty"
    ds.mkdir()
    code, out, err = run_cli("report", "--in", str(ds))
    assert code == 0, err
    assert (ds / "report" / "handpipe.rrd").is_file()
    html = (ds / "report" / "html" / "index.html").read_text()
    assert "handpipe ingest glove" in html


@pytest.mark.skipif(CHROMIUM is None, reason="no headless Chromium to render the report")
def test_html_report_renders_in_headless_chromium(glove_df, run_cli, tmp_path):
    g = glove_df()
    ds = write_glove_dataset(tmp_path / "ds", g)
    code, out, err = run_cli("report", "--in", str(ds), "--html", str(tmp_path / "html"))
    assert code == 0, err
    shot = tmp_path / "shot.png"
    r = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                        "--no-first-run", f"--user-data-dir={tmp_path / 'chrome'}", "--window-size=1100,1400",
                        f"--screenshot={shot}", (tmp_path / "html" / "index.html").as_uri()],
                       capture_output=True, timeout=120)
    assert shot.is_file(), r.stderr.decode()[-500:]
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)
    # rendered, not blank: many distinct colours (text, figures), mostly white page
    assert img.shape[0] >= 1000 and img.shape[1] >= 1000
    assert len(np.unique((img[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)) > 50


def test_cli_report_with_a_synergy_fit(glove_df, run_cli, tmp_path):
    g = glove_df()
    ds = write_glove_dataset(tmp_path / "ds", g)
    write_fit(ds, "glove", synergy_tables(g))
    (ds / "synergies" / "comparisons").mkdir()  # not a fit
    code, out, err = run_cli("report", "--in", str(ds))
    assert code == 0, err
    ch = read_rrd(ds / "report" / "handpipe.rrd")
    assert not any(e.startswith("/synergies/comparisons") for e in ch)
    # synergy weights over the trials: one row per glove frame, on both timelines
    assert len(frames_of(ch["/plots/synergies/glove/weights"])) == len(g)
    assert len(frames_of(ch["/plots/synergies/glove/weights"], "time")) == len(g)
    # SHM error vs DoF per grasp family, for each selection
    for scope in ("all", "circular_power", "prismatic_precision"):
        rb = ch[f"/synergies/glove/shm/ranking/{scope}"][0][1]
        vals = rb.column("BarChart:values")[0].as_py()[0]
        assert vals["shape"] == [24]
        expected = np.degrees(shm_df().query("scope == @scope and selection == 'ranking'").sort_values("k")["rms_joint_error"])
        assert np.allclose(vals["buffer"], expected), "SHM errors are logged in degrees, in k order"
    assert "/synergies/glove/shm/cobos_table_iii/all" in ch
    html = (ds / "report" / "html" / "index.html").read_text()
    for f in ("scree_glove", "loadings_glove", "ranking_glove_loading", "shm_glove"):
        assert f'figures/{f}.png' in html and (ds / "report" / "html" / "figures" / f"{f}.png").is_file()


@needs_rgbd
def test_rgbd_camera_markers_palm_fingertips(glove_df, run_cli, tmp_path):
    g = glove_df()
    ds = write_glove_dataset(tmp_path / "ds", g)
    rgbd = rgbd_tables(ds)
    write_tables(ds, rgbd)
    code, out, err = run_cli("report", "--in", str(ds), "--no-html")
    assert code == 0, err
    ch = read_rrd(ds / "report" / "handpipe.rrd")
    n_all = len(g) + 4
    # the RGB-D trial is laid after the glove trials: frames of its own on the same timelines
    assert len(frames_of(ch["/plots/trial"])) == 4
    for ep in ("/world/camera/image/rgb", "/world/camera/image/depth"):
        fr = frames_of(ch[ep])
        assert len(fr) == 4 and fr.max() < n_all
    # intrinsics shared by all frames: one static pinhole
    assert all(s for s, _ in ch["/world/camera/image"])
    # markers: 10 per frame, one missing in frame 1 → 39 points in 4 rows, with labels
    rb = batch(ch["/world/camera/image/markers"], "Points2D:positions")
    assert rb.num_rows == 4 and sum(len(x) for x in rb.column("Points2D:positions").to_pylist()) == 39
    assert "ring_tip" not in rb.column("Points2D:labels")[1].as_py()
    assert len(frames_of(ch["/world/markers"])) == 4
    # palm frame: 3 valid poses (the last frame has none); the logged transform is the hand's pose in the camera
    rb = batch(ch["/world/hand"], "Transform3D:translation")
    assert rb.num_rows == 3
    tr = np.asarray(rb.column("Transform3D:translation")[0].as_py()[0])
    assert np.allclose(tr, [0, 0, 0.5]), "camera → hand (t = -0.5 z) inverted: the hand sits 0.5 m in front"
    # measured fingertips: 5, 5 − 1 missing, 5, 5
    rb = batch(ch["/world/hand/measured/fingertips"], "Points3D:positions")
    assert [len(x) for x in rb.column("Points3D:positions").to_pylist()] == [5, 4, 5, 5]
    # trial starts clear the per-frame camera/hand entities so a glove trial never shows a stale image
    assert len(frames_of(ch["/world/camera/image/rgb"])) == 4
    clears = [rb for s, rb in ch["/world/hand"] if not s and "Clear:is_recursive" in rb.schema.names]
    assert clears and clears[0].num_rows == 3  # 4 trials → 3 starts after the first


def test_quat_to_matrix_round_trip():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    R = Rotation.random(50, random_state=rng)
    xyzw = R.as_quat()
    wxyz = np.c_[xyzw[:, 3], xyzw[:, :3]]
    from handpipe.stages.rgbd.palm import quaternion_to_rotation  # what log_palm draws the palm poses with

    assert np.allclose(quaternion_to_rotation(wxyz), R.as_matrix(), atol=1e-12)
    assert np.allclose(quaternion_to_rotation(2.5 * wxyz), R.as_matrix(), atol=1e-12)  # scale-free


@needs_rgbd
def test_robot_hand_beside_the_human_with_residuals(tmp_path):
    """A retarget table (dexmart joints + per-finger errors) for the RGB-D frames: robot skeleton, targets from
    the fingertips table, residual segments target → tip, residual series in mm."""
    rgbd = rgbd_tables(tmp_path)
    dex = load_hand("dexmart")
    rng = np.random.default_rng(5)
    ft = rgbd["fingertips"]
    q = dex.random_q(len(ft), rng)
    ret = ft[["subject", "session", "trial", "frame", "sample", "t"]].copy()
    for i, j in enumerate(dex.joint_names):
        ret[j] = q[:, i]
    for f in dex.fingers:
        ret[f"{f}_err_m"] = 0.001 * (1 + np.arange(len(ft)))
    res = log_to_file(tmp_path / "r.rrd", rgbd, robots={"dexmart": {"retarget": ret}})
    ch = read_rrd(tmp_path / "r.rrd")
    base = "/world/hand/robot/dexmart"
    assert all(s for s, _ in ch[base])  # the side-by-side offset is static
    assert len(frames_of(ch[f"{base}/index"])) == len(ft)
    # targets: 5 + 4 (ring missing in frame 1) + 5 + 5; one residual segment per target
    rb = batch(ch[f"{base}/targets"], "Points3D:positions")
    assert [len(x) for x in rb.column("Points3D:positions").to_pylist()] == [5, 4, 5, 5]
    seg = batch(ch[f"{base}/residuals"], "LineStrips3D:strips")
    first = np.asarray(seg.column("LineStrips3D:strips")[0].as_py()[0])
    X = ft[[f"thumb_tip_{a}" for a in "xyz"]].to_numpy()[0]
    # scaled to the subject's finger lengths before FK
    scaled = dex.scaled({f: L for f, L in zip(dex.fingers, (0.115, 0.165, 0.170, 0.160, 0.140))})
    assert np.allclose(first[0], X, atol=1e-6) and np.allclose(first[1], scaled.fingertips(q[:1])[0, 0], atol=1e-6)
    rb = batch(ch["/plots/retarget/dexmart/residual"], "Scalars:scalars")
    assert np.allclose(rb.column("Scalars:scalars")[3].as_py(), 4.0)  # mm
    assert any("scaled" in n and "dexmart" in n for n in res.notes)


def test_html_retarget_residual_histogram(tmp_path):
    rng = np.random.default_rng(0)
    ret = pd.DataFrame({f"{f}_err_m": np.abs(rng.normal(0, 1e-3, 200)) for f in ("thumb", "index", "middle", "ring", "little")})
    ret["reached"] = np.arange(200) % 10 != 0
    ret["iterations"] = 7
    files, _ = report_html.build_report({"dataset": "x"}, {}, robots={"dexmart": {"retarget": ret}})
    html = files["index.html"].decode()
    assert "figures/retarget_residuals_dexmart.png" in html and "90.0% of frames reached" in html
    files, _ = report_html.build_report({"dataset": "x"}, {}, robots={})
    assert "handpipe fit retarget" in files["index.html"].decode()


def test_workspace_cloud_coloured_by_manipulability(tmp_path):
    rng = np.random.default_rng(0)
    ws = pd.DataFrame({"finger": np.repeat(["thumb", "index"], 50), "x": rng.random(100), "y": rng.random(100),
                       "z": rng.random(100), "sigma1": np.linspace(0, 1, 100)})
    res = log_to_file(tmp_path / "w.rrd", {}, robots={"dexco": {"workspace": ws}})
    ch = read_rrd(tmp_path / "w.rrd")
    for f in ("thumb", "index"):
        (static, rb), = ch[f"/workspace/dexco/{f}"]
        assert static and len(rb.column("Points3D:positions")[0].as_py()) == 50
        col = rb.column("Points3D:colors")[0].as_py()
        assert len(set(col)) > 10, "colour follows sigma1"
    assert "workspace" in res.views


@needs_rgbd
def test_html_rgbd_section(glove_df, tmp_path):
    """Detection rates and palm residual figures from the markers/palm_pose tables, fingertip availability."""
    files, _ = report_html.build_report({"dataset": "x"}, {"glove": glove_df(), **rgbd_tables(tmp_path)})
    for f in ("detection_rates", "palm_residual"):
        assert files[f"figures/{f}.png"][:4] == b"\x89PNG"
    html = files["index.html"].decode()
    assert "<td>ring</td><td>3</td><td>4</td><td>75.0</td>" in html
    assert "<td>S01</td><td>115.0</td><td>165.0</td>" in html  # subject finger lengths in mm


def test_report_on_real_graspdb14_recordings(run_cli, shared_data, tmp_path):
    """Real CyberGlove files (H-BRS GraspDB14) through `ingest glove`, then the report."""
    ds = tmp_path / "ds"
    code, out, err = run_cli("-q", "ingest", "glove", str(shared_data / "graspdb14"), "--out", str(ds))
    assert code == 0, err
    g = io.read_table(ds / "glove")
    code, out, err = run_cli("report", "--in", str(ds))
    assert code == 0, err
    ch = read_rrd(ds / "report" / "handpipe.rrd")
    assert len(frames_of(ch["/plots/glove/index"])) == len(g)
    assert len(frames_of(ch["/world/hand/human/index"])) == len(g)
    n_trials = g[["subject", "session", "trial"]].drop_duplicates().shape[0]
    assert len(frames_of(ch["/plots/trial"])) == n_trials
    # time runs at the recordings' own clock (~62.5 Hz), trials end to end
    t = frames_of(ch["/plots/glove/index"], "time").astype("int64") / 1e9
    assert 0.5 * len(g) / 62.5 < t.max() < 2.0 * len(g) / 62.5 + n_trials
    html = (ds / "report" / "html" / "index.html").read_text()
    assert "figures/glove_ranges.png" in html


def test_cli_report_leaves_out_an_unreadable_table(glove_df, run_cli, tmp_path):
    g = glove_df()
    ds = write_glove_dataset(tmp_path / "ds", g)
    write_fit(ds, "glove", synergy_tables(g))
    (ds / "synergies" / "glove" / "shm.parquet").write_bytes(b"PAR1 not really parquet")
    code, out, err = run_cli("report", "--in", str(ds))
    assert code == 0, err
    assert "shm.parquet" in err and "left out" in err
    html = (ds / "report" / "html" / "index.html").read_text()
    assert "not readable" in html and "synergies/glove/shm.parquet" in html
    assert "figures/scree_glove.png" in html  # the rest of the fit is still reported


def test_rgbd_sequence_follows_the_recording_clock():
    """The open-hand folder sorts last by name (sample 2) but was taken first (t = 0): it comes first."""
    fr = pd.DataFrame({"subject": ["S1"] * 3, "session": "1", "trial": ["01_a", "02_b", "su01"], "frame": [1, 2, 0],
                       "sample": [0, 1, 2], "t": [12.5, 24.0, 0.0]})
    order = viz_rerun.rgbd_order({"frames": fr})
    seq = viz_rerun.rgbd_sequence(fr, order)
    assert list(seq["frame"]) == [1, 2, 0] and set(seq["trial"]) == {viz_rerun.RGBD_TRIAL}
    assert list(seq["rgbd_trial"]) == ["01_a", "02_b", "su01"]
    mk = pd.DataFrame({"subject": ["S1"] * 2, "session": "1", "trial": ["su01", "01_a"], "frame": [0, 1], "sample": [2, 0]})
    assert list(viz_rerun.rgbd_sequence(mk, order)["frame"]) == [0, 1]
    idx = viz_rerun.build_trial_index({"frames": seq})
    gf, gt, ok = idx.locate(seq)
    assert ok.all() and np.all(np.diff(gt[np.argsort(gf)]) > 0), "time increases along the sequence"


@pytest.mark.skipif("retarget" not in list_table_schemas(), reason="retarget table schema not installed")
def test_cli_report_glove_retarget_stays_on_the_glove_frames(glove_df, run_cli, tmp_path):
    """A retarget table made from glove frames (sample = frame) keeps the glove trials' frames; the robot is
    scaled to the lengths stored in the table metadata; targets come from the table's target columns."""
    from handpipe.schemas import load_table_schema

    g = glove_df()
    ds = write_glove_dataset(tmp_path / "ds", g)
    write_tables(ds, {k: v for k, v in rgbd_tables(ds).items() if k != "subjects"})  # RGB-D present too
    dex = load_hand("dexmart")
    rng = np.random.default_rng(2)
    q = dex.random_q(len(g), rng)
    ret = g[["subject", "session", "trial", "frame", "grasp", "object"]].copy()
    ret["sample"] = g["frame"]
    ret["residual_m"] = 0.002
    ret["reached"] = False
    ret["iterations"] = 3
    L = {"S01": {"thumb": 0.12, "index": 0.17, "middle": 0.18, "ring": 0.17, "little": 0.15}}
    sc = dex.scaled(L["S01"])
    tips = sc.fingertips(q)
    for k, f in enumerate(dex.fingers):
        ret[f"{f}_err_m"] = 0.002
        ret[f"{f}_sigma1"] = 0.5
        ret[f"{f}_sigma2"] = 1e-4
        for a, ax in enumerate("xyz"):
            ret[f"{f}_target_{ax}"] = tips[:, k, a] + 0.002 * (a == 0)
    for i, j in enumerate(dex.joint_names):
        ret[j] = q[:, i]
    for c in load_table_schema("retarget").column_names:  # fidelity columns: not what this test is about
        if c not in ret:
            ret[c] = np.nan
    ret = ret[[c for c in load_table_schema("retarget").column_names] + list(dex.joint_names)]
    io.write_table(ds / "retarget" / "dexmart.parquet", ret, "retarget",
                   extra_metadata={"robot": "dexmart", "scaled_lengths_m": L, "joints": list(dex.joint_names)})
    code, out, err = run_cli("-v", "report", "--in", str(ds), "--no-html")
    assert code == 0, err
    ch = read_rrd(ds / "report" / "handpipe.rrd")
    robot = frames_of(ch["/world/hand/robot/dexmart/index"])
    human = frames_of(ch["/world/hand/human/index"])
    assert np.array_equal(robot, human), "glove-made retarget rows sit on the glove frames"
    # S01 rows: the residual segment ends at the tip of the robot scaled to the metadata lengths, 2 mm from the target
    seg = batch(ch["/world/hand/robot/dexmart/residuals"], "LineStrips3D:strips")
    s0 = np.asarray(seg.column("LineStrips3D:strips")[0].as_py()[0])
    assert np.allclose(s0[1], tips[0, 0], atol=1e-6) and np.linalg.norm(s0[0] - s0[1]) == pytest.approx(0.002, abs=1e-6)
    # the residual series comes from the err columns, in mm
    rb = batch(ch["/plots/retarget/dexmart/residual"], "Scalars:scalars")
    assert np.allclose(rb.column("Scalars:scalars")[0].as_py(), 2.0)


def test_from_rgbd_tells_fingertip_rows_from_glove_rows(glove_df, tmp_path):
    ft = rgbd_tables(tmp_path)["fingertips"] if "subjects" in list_table_schemas() else pd.DataFrame(
        {"subject": ["S01"] * 4, "session": "1", "trial": "rgbd1", "frame": range(4), "sample": range(4)})
    ret_rgbd = ft[["subject", "session", "trial", "frame", "sample"]].copy()
    assert viz_rerun.from_rgbd(ret_rgbd, ft)
    g = glove_df()
    ret_glove = g[["subject", "session", "trial", "frame"]].assign(sample=g["frame"])
    assert not viz_rerun.from_rgbd(ret_glove, ft)
    assert not viz_rerun.from_rgbd(ret_rgbd, None)


def test_html_workspace_figure():
    rng = np.random.default_rng(0)
    ws = pd.DataFrame({"finger": np.repeat(["thumb", "index"], 100), "sample": np.tile(np.arange(100), 2),
                       "x": rng.random(200) * 0.1, "y": rng.random(200) * 0.1, "z": rng.random(200) * 0.1,
                       "sigma1": rng.random(200), "sigma2": rng.random(200)})
    files, _ = report_html.build_report({"dataset": "x"}, {}, robots={"dexco": {"workspace": ws}})
    assert files["figures/workspace_dexco.png"][:4] == b"\x89PNG"
    assert "median σ1 index" in files["index.html"].decode()


def test_cli_report_spawn_opens_the_viewer_on_the_saved_file(glove_df, run_cli, tmp_path, monkeypatch):
    from handpipe.pipeline import cmd_report

    calls = []
    monkeypatch.setattr(cmd_report.subprocess, "Popen", lambda args, **kw: calls.append(args))
    ds = write_glove_dataset(tmp_path / "ds", glove_df())
    rrd = tmp_path / "out" / "x.rrd"
    code, out, err = run_cli("report", "--in", str(ds), "--save", str(rrd), "--no-html", "--spawn")
    assert code == 0, err
    assert rrd.is_file() and len(calls) == 1 and calls[0][-1] == str(rrd) and calls[0][1:3] == ["-m", "rerun"]


def test_cli_report_jobs_2_renders_html_in_a_worker(glove_df, run_cli, tmp_path):
    g = glove_df()
    ds = write_glove_dataset(tmp_path / "ds", g)
    write_fit(ds, "glove", synergy_tables(g))
    code, out, err = run_cli("report", "--in", str(ds), "--jobs", "2")
    assert code == 0, err
    html = (ds / "report" / "html" / "index.html").read_text()
    assert "figures/scree_glove.png" in html and (ds / "report" / "html" / "figures" / "scree_glove.png").is_file()
    assert len(frames_of(read_rrd(ds / "report" / "handpipe.rrd")["/plots/glove/index"])) == len(g)


def test_grouped_synergy_weights_rows_are_skipped(glove_df, tmp_path):
    """Rows of C averaged over subjects (null subject/trial/frame) are not frames: only frame rows are plotted."""
    g = glove_df()
    tabs = synergy_tables(g)
    w = tabs["synergy_weights"]
    grouped = w.iloc[:5].copy()
    for c in ("subject", "session", "trial", "frame", "t"):
        grouped[c] = None
    grouped["frame"] = pd.array([None] * 5, dtype="Int64")
    tabs["synergy_weights"] = pd.concat([w, grouped], ignore_index=True)
    log_to_file(tmp_path / "r.rrd", {"glove": g}, fits={"glove": tabs})
    ch = read_rrd(tmp_path / "r.rrd")
    assert len(frames_of(ch["/plots/synergies/glove/weights"])) == len(g)


def test_skeleton_in_chunks_equals_one_batch(glove_df, tmp_path, monkeypatch):
    g = glove_df()
    log_to_file(tmp_path / "one.rrd", {"glove": g})
    monkeypatch.setattr(viz_rerun, "FK_CHUNK", 37)
    res = log_to_file(tmp_path / "many.rrd", {"glove": g})
    a, b = read_rrd(tmp_path / "one.rrd"), read_rrd(tmp_path / "many.rrd")
    for ep in ("/world/hand/human/index", "/world/hand/human/fingertips"):
        assert np.array_equal(frames_of(a[ep]), frames_of(b[ep]))
        col = "LineStrips3D:strips" if ep.endswith("index") else "Points3D:positions"
        va = [x for s, rb in a[ep] if not s for x in rb.column(col).to_pylist()]
        vb = [x for s, rb in b[ep] if not s for x in rb.column(col).to_pylist()]
        assert va == vb
    assert res.entities.count("/world/hand/human/index".lstrip("/")) == 1


def test_cli_report_draws_a_urdf_robot_and_warns_when_its_file_is_gone(glove_df, run_cli, shared_data, tmp_path, monkeypatch):
    """A retarget table made from a URDF robot is drawn with the model file and tips its metadata records
    (from any working directory); when that file is gone the report warns and leaves that robot out."""
    src = shared_data / "dex-urdf" / "allegro_hand" / "allegro_hand_right.urdf"
    (tmp_path / "robots").mkdir()
    urdf = tmp_path / "robots" / src.name
    shutil.copy(src, urdf)
    ds = write_glove_dataset(tmp_path / "ds", glove_df())
    monkeypatch.chdir(tmp_path / "robots")
    # a relative --robot path and two of the four fingers (the fingers --tips does not name keep the proposal, so
    # the other two are left out with =none): the report must use the recorded file and tips
    code, _, err = run_cli("-q", "fit", "retarget", "--in", str(ds), "--robot", src.name,
                           "--tips", "thumb=link_15.0_tip,index=link_3.0_tip,middle=none,ring=none")
    assert code == 0, err
    meta = io.table_metadata(ds / "retarget" / "allegro_hand_right.parquet")["extra"]
    assert meta["robot_source"] == str(urdf.resolve())
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    code, out, err = run_cli("report", "--in", str(ds), "--no-html")
    assert code == 0, err
    ch = read_rrd(ds / "report" / "handpipe.rrd")
    base = "/world/hand/robot/allegro_hand_right"
    assert len(frames_of(ch[f"{base}/thumb"])) and len(frames_of(ch[f"{base}/index"]))
    assert f"{base}/middle" not in ch, "the recorded tips (thumb, index), not the URDF's proposal"
    assert len(frames_of(ch[f"{base}/index"])) == len(frames_of(ch["/world/hand/human/index"]))
    # the model file is gone: a warning naming it, the rest of the report as before
    urdf.unlink()
    code, out, err = run_cli("report", "--in", str(ds), "--no-html")
    assert code == 0, err
    words = " ".join(err.split())  # the console wraps long lines
    assert "warning: robot allegro_hand_right: its model file" in words and "not drawn" in words, err
    assert str(urdf.resolve()) in err.replace("\n", ""), err
    ch = read_rrd(ds / "report" / "handpipe.rrd")
    assert not any(e.startswith(base) for e in ch) and "/world/hand/human/index" in ch


def test_robot_model_from_the_retarget_metadata(tmp_path):
    """Which model a retarget table is drawn with: the recorded model file, else the shipped model (by the
    table's name or its recorded shipped source); a recorded file that is gone is a warning and None."""
    from handpipe.pipeline import paths

    model_file = paths.model_file_resolver(tmp_path)
    res = viz_rerun.LogResult()
    h = viz_rerun.robot_model("mydex", {"robot_source": "schemas/hands/dexmart.json"}, load_hand, model_file, res)
    assert h is not None and h.name == load_hand("dexmart").name and not res.warnings
    h = viz_rerun.robot_model("dexmart", {}, load_hand, model_file, res)
    assert h is not None and not res.warnings
    gone = tmp_path / "gone" / "dexmart.json"
    assert viz_rerun.robot_model("dexmart", {"robot_source": str(gone)}, load_hand, model_file, res) is None
    assert len(res.warnings) == 1 and str(gone) in res.warnings[0]
    # a relative recorded path (older tables) is looked up in the working directory, then the dataset
    from handpipe.schemas import resource_dir

    shutil.copy(resource_dir("hands") / "dexmart.json", tmp_path / "m.json")
    assert paths.robot_source_file("m.json", tmp_path) == tmp_path / "m.json"
    assert viz_rerun.robot_model("m", {"robot_source": "m.json"}, load_hand, model_file, res) is not None


def test_glove_table_is_read_decimated_and_streamed_for_a_large_dataset(glove_df, run_cli, tmp_path):
    """``io.read_table_decimated``: every k-th row of the (selected) table in table order, at most max_rows;
    ``report --max-glove-frames`` logs that many glove frames and says so."""
    g = glove_df()
    root = tmp_path / "ds" / "glove"
    io.write_table(root, g, "glove")
    whole = io.read_table(root)
    d, n, k = io.read_table_decimated(root, 50)
    assert (n, k) == (len(whole), -(-len(whole) // 50)) and len(d) <= 50
    pd.testing.assert_frame_equal(d.reset_index(drop=True), whole.iloc[::k].reset_index(drop=True))
    flt = [("subject", "in", ["S02"])]
    d2, n2, k2 = io.read_table_decimated(root, 10, flt)
    sel = io.read_table(root, filters=flt)
    assert n2 == len(sel) == 75 and k2 == 8
    pd.testing.assert_frame_equal(d2.reset_index(drop=True), sel.iloc[::8].reset_index(drop=True))
    same, n3, k3 = io.read_table_decimated(root, 0)
    assert k3 == 1 and len(same) == len(whole)
    code, out, err = run_cli("report", "--in", str(tmp_path / "ds"), "--no-html", "--max-glove-frames", "40")
    assert code == 0, err
    assert "every 6-th shown (38 frames; --max-glove-frames 40)" in out + err
