"""Glove–camera sync and glove calibration from camera fingertips: round trips with known truth."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from handpipe.pipeline import io
from handpipe.pipeline.errors import InputError
from handpipe.stages import sync as S
from handpipe.stages.glove import calibration_fit as CF
from handpipe.stages.glove.calibration import GainOffsetCalibration, MatrixCalibration, PointMapCalibration

FLEXION = ("mcpj", "pipj", "dipj", "ipj")


# --------------------------------------------------------------------------- clock alignment (no rendering)
def _signals(rng, n_glove=4000, rate=100.0, offset=0.42, drift=60.0, cam_rate=30.0, noise=0.001):
    """Finger-like signals: smooth closes/opens (minimum-jerk) with rests between, as the glove and a camera see them."""
    t_g = np.arange(n_glove) / rate
    k = int(n_glove / rate / 1.5) + 2
    knots = np.cumsum(rng.uniform(0.8, 2.5, k))
    levels = rng.uniform(0.08, 0.16, (k, 5))
    sig = np.empty((n_glove, 5))
    for f in range(5):
        sig[:, f] = np.interp(t_g, knots, levels[:, f])
    sig = np.apply_along_axis(lambda c: np.convolve(c, np.ones(25) / 25, mode="same"), 0, sig)
    t_c = np.arange(int((t_g[-1] - offset - 1) * cam_rate)) / cam_rate
    t_c = t_c[offset + (1 + 1e-6 * drift) * t_c <= t_g[-1]]
    cam = S.glove_at_camera_times(t_g, sig, t_c, offset, drift)
    cam = 1.1 * cam - 0.01 + rng.normal(0, noise, cam.shape)   # the glove's miscalibration: other scale, same timing
    cam[rng.uniform(size=cam.shape) < 0.3] = np.nan              # hidden markers
    return t_g, sig, t_c, cam


def test_glove_at_camera_times_interpolates_and_masks():
    t = np.arange(5) * 0.01
    v = np.column_stack([t * 10, -t])
    out = S.glove_at_camera_times(t, v, np.array([-0.5, 0.0, 0.005, 0.1]), offset_s=0.01, drift_ppm=0.0)
    assert np.allclose(out[1], [0.1, -0.01]) and np.allclose(out[2], [0.15, -0.015])
    assert np.isnan(out[0]).all() and np.isnan(out[3]).all()


def test_fit_clock_recovers_offset_and_drift():
    """A 3-minute session: drift within 50 ppm (its standard error shrinks as duration^-1.5: ~70 ppm at 40 s)."""
    t_g, sig, t_c, cam = _signals(np.random.default_rng(3), n_glove=18000)
    fit = S.fit_clock(t_g, sig, t_c, cam, max_offset=5.0)
    assert fit.observable and fit.method == "xcorr+refine"
    assert abs(fit.offset_s - 0.42) < 0.002, fit
    assert abs(fit.drift_ppm - 60.0) < 50.0 and fit.drift_se_ppm < 25.0, fit
    assert fit.score > 0.95
    # 40 s: the drift's s.e. (~70 ppm) is over 25 ppm (2 s.e. > 50 ppm), so the drift is held at 0 and the method says so; the offset
    # still pairs the frames within a glove sample (60 ppm over 20 s is 1.2 ms)
    short = S.fit_clock(*_signals(np.random.default_rng(3), n_glove=4000), max_offset=5.0)
    assert "drift unobservable" in short.method and short.drift_ppm == 0.0 and np.isnan(short.drift_se_ppm), short
    assert abs(short.offset_s - 0.42) < 0.005, short
    # kept when asked to (max_drift_se_ppm=inf): within its 3 s.e. of the truth, and that s.e. is what the rule saw
    kept = S.fit_clock(*_signals(np.random.default_rng(3), n_glove=4000), max_offset=5.0, max_drift_se_ppm=np.inf)
    assert abs(kept.drift_ppm - 60.0) < 3 * kept.drift_se_ppm and kept.drift_se_ppm > 50.0, kept
    assert f"s.e. {kept.drift_se_ppm:.0f} ppm" in short.method
    fixed = S.fit_clock(*_signals(np.random.default_rng(3), n_glove=4000, drift=0.0), max_offset=5.0, drift=False)
    assert fixed.method.endswith("(no drift)") and fixed.drift_ppm == 0.0 and abs(fixed.offset_s - 0.42) < 0.002


def test_fit_clock_never_reports_an_offset_outside_max_offset():
    """The lag is searched within ±max_offset: a true offset of 0.42 s with a bound of 0.1 s (or less than one glove
    sample) is unobservable with the reason, never a fit outside the bound; a bound above it finds it."""
    sig = _signals(np.random.default_rng(3), n_glove=4000)
    for bound in (0.001, 0.1, 0.4):
        fit = S.fit_clock(*sig, max_offset=bound)
        assert not fit.observable and np.isnan(fit.offset_s), (bound, fit)
        assert "search bound" in fit.method and f"±{bound:g} s" in fit.method and "raise --max-offset" in fit.method
    assert "less than one glove sample" in S.fit_clock(*sig, max_offset=0.001).method
    fit = S.fit_clock(*sig, max_offset=0.5)
    assert fit.observable and abs(fit.offset_s - 0.42) < 0.005, fit


def test_fit_clock_says_which_condition_failed():
    """Few camera frames of a moving hand: the reason is the frame count, not 'too little motion'."""
    t_g, sig, t_c, cam = _signals(np.random.default_rng(3), n_glove=4000)
    cam = cam.copy()
    cam[8:] = np.nan
    cam[:8] = np.nan_to_num(cam[:8], nan=0.1) + np.linspace(0, 0.05, 8)[:, None]   # 8 frames, plenty of motion
    fit = S.fit_clock(t_g, sig, t_c, cam, max_offset=5.0)
    assert not fit.observable and "too few camera frames" in fit.method and "needs 20" in fit.method, fit.method
    assert "too little motion" not in fit.method, fit.method


def test_fit_clock_static_is_unobservable():
    t_g, sig, t_c, cam = _signals(np.random.default_rng(4))
    still = np.full_like(sig, 0.12)
    fit = S.fit_clock(t_g, still, t_c, np.where(np.isfinite(cam), 0.12, np.nan))
    assert not fit.observable and "too little motion" in fit.method and np.isnan(fit.offset_s)


# --------------------------------------------------------------------------- calibration model (no rendering)
def test_compose_writes_the_correction_into_each_model():
    rng = np.random.default_rng(0)
    sensors = ("a", "b", "c")
    raw = rng.integers(0, 255, (50, 3)).astype(np.uint8)
    g, o = np.array([1.05, 0.93, 1.0]), np.array([0.02, -0.05, 0.0])
    priors = [GainOffsetCalibration(sensors, [0.01, -0.012, 0.008], [100, 120, 90]),
              MatrixCalibration(sensors, rng.normal(0, 0.01, (3, 3)), rng.normal(0, 0.1, 3)),
              MatrixCalibration(sensors, rng.normal(0, 0.5, (3, 3)), rng.normal(0, 5, 3), unit="deg"),
              PointMapCalibration(sensors, [[[0, -10], [0.5, 30], [1, 95]]] * 3, "deg", 254.0)]
    for prior in priors:
        got = CF.compose(prior, g, o).apply(raw)
        assert np.allclose(got, prior.apply(raw) * g + o), prior.model


def _synthetic_session(rng, n=900):
    """Camera fingertips = FK of the true angles + 1.5 mm noise; the glove reads them through a wrong calibration."""
    from handpipe.stages import grasp_synthesis as gs
    from handpipe.stages.glove.layouts import load_layout
    from handpipe.stages.glove.mapping import load_mapping
    from handpipe.stages.handmodel import load_hand
    from handpipe.stages.simulate import anatomical, physical_sensor_angles

    layout = load_layout("cyberglove22")
    mp = load_mapping("default", layout)
    model = load_hand("human24")
    # postures spread between rest, open and a few grasps, each joint with its own scatter
    keys = np.vstack([gs.rest_posture(), gs.open_posture(), np.zeros(24)] +
                     [gs.synthesize_grasp(model, o, t).q for o, t in (("cylinder_d40", "hold"), ("pen", "write"),
                                                                      ("sphere_d70", "hold"))])
    w = rng.dirichlet(np.ones(len(keys)) * 0.5, n)
    q = anatomical(np.clip(w @ keys + rng.normal(0, np.deg2rad(4), (n, 24)), model.lower, model.upper))
    s, names = physical_sensor_angles(np.hstack([q, np.zeros((n, 2)) + rng.normal(0, 0.2, (n, 2))]))
    s = s[:, [names.index(x) for x in layout.sensors]]
    g = 1 + rng.uniform(-0.1, 0.1, len(layout.sensors))
    o = rng.uniform(-np.deg2rad(5), np.deg2rad(5), len(layout.sensors))
    s_prior = (s - o) / g
    tips = model.fingertips(q) + rng.normal(0, 0.0015 / np.sqrt(3), (n, 5, 3))
    tips[rng.uniform(size=(n, 5)) < 0.2] = np.nan
    return layout, mp, model, s_prior, tips, g, o


def test_glove_calibration_fit_recovers_truth_on_synthetic_fingertips():
    """Observed sensors within 3 % / 1°; every fitted sensor within 3.5 standard errors of the truth (the s.e. are
    honest); wrist sensors kept and listed; tip error after within 1.5x the camera noise."""
    rng = np.random.default_rng(1)
    layout, mp, model, s_prior, tips, g, o = _synthetic_session(rng, n=2000)
    est = CF.GloveCalibrationFit().fit(s_prior, tips, model, mp.matrix, layout.sensors)
    names = np.array(layout.sensors)
    wrist = np.isin(names, ["wrist_pitch", "wrist_yaw"])
    assert not est.observed_[wrist].any() and np.all(est.gain_[wrist] == 1) and np.all(est.offset_[wrist] == 0)
    assert all("hand frame" in r for r in np.array(est.reasons_, dtype=object)[wrist])
    obs = est.observed_
    assert obs.sum() >= 4 and {"middle_index_abduction", "ring_middle_abduction", "thumb_abduction"} <= set(names[obs]), \
        list(zip(names, est.reasons_))
    assert np.all(np.abs(est.gain_[obs] / g[obs] - 1) < 0.03), np.c_[names[obs], est.gain_[obs] / g[obs] - 1]
    assert np.all(np.abs(np.rad2deg(est.offset_[obs] - o[obs])) < 1.0), np.c_[names[obs], np.rad2deg(est.offset_[obs] - o[obs])]
    fitted = ~wrist
    assert np.all(np.abs(est.gain_[fitted] - g[fitted]) < 3.5 * est.gain_se_[fitted])
    assert np.all(np.abs(est.offset_[fitted] - o[fitted]) < 3.5 * est.offset_se_[fitted])
    assert all(("weakly observed" in r) for r, ob, f in zip(est.reasons_, obs, fitted) if f and not ob)
    assert est.error_after_ < 0.5 * est.error_before_ and est.error_after_ < 1.5 * 0.0015


def test_glove_calibration_fit_static_glove_is_not_fitted():
    rng = np.random.default_rng(2)
    layout, mp, model, s_prior, tips, g, o = _synthetic_session(rng, n=200)
    still = np.repeat(s_prior[:1], len(s_prior), axis=0)
    est = CF.GloveCalibrationFit().fit(still, np.repeat(tips[:1], len(tips), axis=0), model, mp.matrix, layout.sensors)
    assert not est.observed_.any()
    assert np.all(est.gain_ == 1) and np.all(est.offset_ == 0)
    assert sum("too little motion" in r for r in est.reasons_) == 20


# --------------------------------------------------------------------------- end to end on a simulated session
@pytest.fixture(scope="module")
def synced(tmp_path_factory, run_cli):
    d = tmp_path_factory.mktemp("sync")
    sim, ds = d / "sim", d / "ds"
    code, out, err = run_cli("--quiet", "simulate", "--out", str(sim), "--subjects", "1", "--seed", "5", "--rate", "100",
                             "--grasps", "cylinder_d40:hold,pen:write,sphere_d70:hold,mug:move", "--camera-rate", "20",
                             "--clock-offset", "-0.83", "--clock-drift", "60", "--glove-miscalibration", "gain=0.1,offset_deg=5",
                             "--jobs", "1")
    assert code == 0, err
    for args in (("ingest", "glove", str(sim / "glove")), ("ingest", "rgbd", str(sim / "rgbd"))):
        code, out, err = run_cli("--quiet", *args, "--out", str(ds))
        assert code == 0, err
    return sim, ds


@pytest.mark.slow
def test_simulated_sync_session_layout(synced):
    sim, _ = synced
    truth = pd.read_parquet(sim / "truth" / "sync.parquet")
    assert truth.offset_s.tolist() == [-0.83] and truth.drift_ppm.tolist() == [60.0]
    frames = pd.read_csv(sim / "rgbd" / "su01" / "frames.csv")
    assert np.allclose(np.diff(frames.t), 1 / 20)                    # the camera's own regular clock
    assert frames.open_hand.sum() >= 5 and frames.color.str.endswith(".jpg").all()
    trials = pd.read_csv(sim / "glove" / "trials.csv")
    assert len(trials) == 1 and trials.file[0].endswith("_stream.raw")
    joints = pd.read_parquet(sim / "truth" / "joints.parquet")
    assert np.allclose(np.diff(joints.t), 0.01)                       # one continuous glove stream at 100 Hz
    cal = pd.read_parquet(sim / "truth" / "glove_calibration.parquet")
    assert len(cal) == 22 and cal.gain.between(0.9, 1.1).all() and np.rad2deg(cal.offset).abs().max() <= 5


@pytest.mark.slow
def test_fit_sync_and_glove_calibration_recover_truth(synced, run_cli, tmp_path):
    """The acceptance of the issue on a simulated session: offset within one glove sample, drift within its 3 s.e. (50 ppm
    needs minutes: test_fit_clock_recovers_offset_and_drift), observed sensors' gains within 3 % and offsets within 1°,
    tip distance after within 1.5x the camera's own error."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    from bench_calibration import evaluate

    sim, ds = synced
    code, out, err = run_cli("fit", "sync", "--in", str(ds))
    assert code == 0, err
    assert "offset" in out and "ms" in out
    code, out, err = run_cli("fit", "glove-calibration", "--in", str(ds))
    assert code == 0, err
    assert "before ->" in out and "wrist_pitch" in out
    r = evaluate(sim, ds)
    assert r["offset_err_ms"] < 10.0, r
    # a 40 s session leaves the drift's s.e. near 60 ppm (test_fit_clock_recovers_offset_and_drift: 50 ppm in 3 min):
    # kept within its 3 s.e. when that is under 25 ppm, else held at 0 (pairing error |60 ppm| x 20 s = 1.2 ms)
    sy = io.read_table(ds / "sync" / "sync.parquet")
    if sy.method.str.contains("drift unobservable").all():
        assert (sy.drift_ppm == 0).all() and sy.drift_se_ppm.isna().all(), sy
    else:
        assert r["drift_err_ppm"] < 3 * r["drift_se_ppm"], r
    # every sensor the fit calls observed is within 3 % and 1° (on 40 s of grasping these are abduction sensors: 40 s
    # are ~13 independent 3 s blocks of camera error; flexion sensors move together and stay "weakly observed", see
    # docs/calibration.md)
    assert r["n_observed"] >= 2, r
    assert r["max_gain_err_pct_observed"] < 3.0 and r["max_offset_err_deg_observed"] < 1.0, r
    if r["flexion_observed"]:
        assert r["max_gain_err_pct_flexion"] < 3.0 and r["max_offset_err_deg_flexion"] < 1.0, r
    assert r["tip_after_mm"] <= 1.5 * r["camera_tip_mm"] and r["tip_after_mm"] < 0.5 * r["tip_before_mm"], r
    tab = io.read_table(ds / "glove_calibration" / "glove_calibration.parquet")
    assert set(tab.columns) >= {"sensor", "gain", "offset", "gain_se", "offset_se", "observed"}
    assert not tab.set_index("sensor").loc[["wrist_pitch", "wrist_yaw"], "observed"].any()
    # the calibration file is what ingest glove --calibration reads, and it brings the glove closer to the truth
    cal_file = ds / "glove_calibration" / "S1.json"
    assert json.loads(cal_file.read_text())["model"] == "matrix"
    code, out, err = run_cli("--quiet", "ingest", "glove", str(sim / "glove"), "--out", str(tmp_path / "re"), "--calibration", str(cal_file))
    assert code == 0, err
    truth = pd.read_parquet(sim / "truth" / "joints.parquet")
    before = io.read_table(ds / "glove").sort_values("frame")
    after = io.read_table(tmp_path / "re" / "glove").sort_values("frame")
    cols = ["index_mcp_fe", "middle_mcp_fe", "ring_mcp_fe", "little_mcp_fe", "thumb_tmc_aa"]
    e0 = np.abs(before[cols].to_numpy() - truth[cols].to_numpy()).mean()
    e1 = np.abs(after[cols].to_numpy() - truth[cols].to_numpy()).mean()
    assert e1 < 0.5 * e0, (np.rad2deg(e0), np.rad2deg(e1))


@pytest.mark.slow
def test_fit_sync_without_camera_frames_is_a_clear_error(synced, run_cli, tmp_path):
    sim, ds = synced
    only_glove = tmp_path / "g"
    code, out, err = run_cli("--quiet", "ingest", "glove", str(sim / "glove"), "--out", str(only_glove))
    assert code == 0, err
    code, out, err = run_cli("fit", "sync", "--in", str(only_glove))
    assert code == 1 and "fingertips" in (out + err) and "no camera frames" in (out + err)
    # fingertips of another subject only: the glove session has no camera frames
    ft = io.read_table(ds / "fingertips")
    ft["subject"] = "S9"
    with pytest.raises(InputError, match="expected camera frames.*subject S1 session 1"):
        S.sync_sessions(io.read_table(ds / "glove"), ft, {})


@pytest.mark.slow
def test_committed_sync_session_calibrates(repo, run_cli, tmp_path):
    """sample_data/sync (what `make demo` calibrates): a synchronised session within the sample budget, aligned to
    within one glove sample and recalibrated to a smaller fingertip error than its prior."""
    sd = repo / "sample_data" / "sync"
    if not (sd / "truth" / "sync.parquet").exists():
        pytest.skip("sample_data/sync is absent (make sample-data)")
    ds = tmp_path / "ds"
    for args in (("ingest", "glove", str(sd / "glove")), ("ingest", "rgbd", str(sd / "rgbd")), ("fit", "sync"),
                 ("fit", "glove-calibration")):
        io_args = ("--out", str(ds)) if args[0] == "ingest" else ("--in", str(ds))
        extra = ("--no-drift",) if args[-1] == "sync" else ()
        code, out, err = run_cli("--quiet", *args, *io_args, *extra)
        assert code == 0, err
    got = io.read_table(ds / "sync" / "sync.parquet")
    truth = pd.read_parquet(sd / "truth" / "sync.parquet")
    assert abs(got.offset_s[0] - truth.offset_s[0]) < 0.010
    meta = io.table_metadata(ds / "glove_calibration" / "glove_calibration.parquet")["extra"]["subjects"][0]
    assert meta["median_tip_error_after_m"] < 0.5 * meta["median_tip_error_before_m"]
    assert (ds / "glove_calibration" / "S1.json").is_file()


def test_report_section_shows_alignment_and_before_after():
    from handpipe.stages.report_html import calibration_section

    sync = pd.DataFrame([{"subject": "S1", "session": "1", "glove_trial": "s", "offset_s": 0.37, "drift_ppm": 12.0, "score": 0.99,
                          "method": "xcorr+refine", "offset_se_s": 0.001, "drift_se_ppm": 30.0, "camera_frames": 500,
                          "residual": 0.05}])
    cal = pd.DataFrame([{"subject": "S1", "sensor": "wrist_pitch", "gain": 1.0, "offset": 0.0, "gain_se": np.nan,
                         "offset_se": np.nan, "observed": False, "reason": "does not move a fingertip"}])
    runs = [{"stage": "fit.glove_calibration", "summary": {"subjects": [
        {"subject": "S1", "frames": 500, "observed": 4, "median_tip_error_before_m": 0.0067, "median_tip_error_after_m": 0.002}]}}]
    s = calibration_section({"sync": sync, "glove_calibration": cal}, runs)
    assert "+370.0" in s.html and "6.7" in s.html and "2.0" in s.html and "does not move a fingertip" in s.html
    assert calibration_section({}, []) is None


# --------------------------------------------------------------------------- CLI on the synchronised sample session
@pytest.fixture(scope="module")
def sample_sync_ds(tmp_path_factory, repo, run_cli):
    ds = tmp_path_factory.mktemp("sync") / "ds"
    for kind in ("glove", "rgbd"):
        code, out, err = run_cli("--quiet", "ingest", kind, str(repo / "sample_data" / "sync" / kind), "--out", str(ds))
        assert code == 0, err
    return ds


def _copy_ds(ds, tmp_path):
    import shutil

    shutil.copytree(ds, tmp_path / "ds", symlinks=True)
    return tmp_path / "ds"


def test_glove_calibration_refuses_when_no_session_is_aligned(sample_sync_ds, run_cli, tmp_path):
    """fit sync within a bound below the true 0.37 s: unobservable; glove-calibration then fails with one line (count and a
    reason), writes nothing, instead of a 'fit' of the prior from 0 frames."""
    ds = _copy_ds(sample_sync_ds, tmp_path)
    code, out, err = run_cli("fit", "sync", "--in", str(ds), "--max-offset", "0.1")
    assert code == 0 and "search bound" in err and "offset +" not in out, out + err
    code, out, err = run_cli("fit", "glove-calibration", "--in", str(ds))
    assert code == 1, out + err
    line, = err.strip().splitlines()
    assert "no session could be aligned: 1 of 1 unobservable; e.g. the best lag is at the search bound" in line, line
    assert not (ds / "glove_calibration").exists()


def test_glove_calibration_names_a_sync_table_of_other_columns(sample_sync_ds, run_cli, tmp_path):
    import os

    ds = _copy_ds(sample_sync_ds, tmp_path)
    code, out, err = run_cli("fit", "sync", "--in", str(ds))
    assert code == 0, err
    real = os.path.realpath(ds / "sync" / "sync.parquet")   # the committed file of the snapshot, replaced by another table
    os.chmod(real, 0o644)
    os.unlink(real)
    pd.DataFrame({"subject": ["S1"], "foo": [1]}).to_parquet(real)
    code, out, err = run_cli("fit", "glove-calibration", "--in", str(ds))
    assert code == 1, out + err
    line, = err.strip().splitlines()
    assert "sync" in line and "found columns subject, foo" in line and "'offset_s'" in line and "fit sync" in line, line
