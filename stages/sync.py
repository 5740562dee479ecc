"""Glove–camera clock alignment: the offset and drift between a glove stream and an RGB-D sequence.

The glove (~100 Hz) and the camera (~30 Hz) run on their own clocks.  Both see the
hand close and open, so the alignment is found by matching one signal each of them
measures: per finger, the distance from the fingertip to the finger's base in the
hand frame — from the camera's fingertips directly, from the glove through FK of the
subject-scaled human24 model.  A calibration error of the glove changes that signal's
scale and shape, not its timing, so each finger gets its own polynomial map.

Clock model (one per glove recording)::

    t_glove = offset_s + (1 + drift_ppm·1e-6) · t_camera

1. coarse: the lag (on a grid of one glove sample) maximising the mean Pearson
   correlation over fingers of the camera signal and the glove signal interpolated at
   ``t_camera + lag``, over ``|lag| ≤ max_offset`` (a best lag on the bound is *unobservable*: the peak may lie
   beyond it);
2. refined, within the same bound (an offset that runs into it is *unobservable* too): robust non-linear least squares (``scipy.optimize.least_squares``, soft-L1)
   of offset and drift, with per trial and finger a cubic map between the standardised
   signals solved linearly at every step (variable projection), the glove interpolated
   linearly at the modelled glove times; standard errors from the Jacobian.

Too little motion (no finger whose signal varies by ``min_motion`` m in both streams)
is *unobservable*: no alignment is fitted and the result says why.
``glove_at_camera_times`` applies a fitted alignment: the glove interpolated at camera times.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from handpipe.schemas.errors import InputError

FINGERS = ("thumb", "index", "middle", "ring", "little")
MIN_FRAMES = 20          # camera frames with fingertips needed to fit an alignment
# per finger, the camera signal is a cubic of the glove's: a glove calibration error bends the relation
# (FK is non-linear in the angles) but does not shift it in time
POLY_DEGREE = 3
MIN_SEGMENT_FRAMES = 100  # camera frames a segment (trial) needs for a map of its own
MAX_DRIFT_SE_PPM = 25.0  # ppm: a drift is kept when 2 s.e. stay within 50 ppm, else held at 0
MIN_MOTION_M = 0.005     # m: s.d. a finger's tip-to-base distance must reach in both streams to carry timing


@dataclass
class ClockFit:
    offset_s: float
    drift_ppm: float
    score: float          # mean Pearson correlation over the fingers used, at the fit
    method: str           # "xcorr+refine", "xcorr+refine (no drift)", "xcorr+refine (drift unobservable: …)" or "unobservable: <why>"
    offset_se_s: float = float("nan")
    drift_se_ppm: float = float("nan")
    frames: int = 0
    residual: float = float("nan")
    fingers: tuple[str, ...] = ()

    @property
    def observable(self) -> bool:
        return not self.method.startswith("unobservable")


def tip_base_distance(tips: np.ndarray, bases: np.ndarray) -> np.ndarray:
    """(n, F, 3) fingertips and (F, 3) finger bases (hand frame, m) -> (n, F) distances (NaN stays NaN)."""
    return np.linalg.norm(np.asarray(tips, float) - np.asarray(bases, float)[None], axis=2)


def glove_at_camera_times(t_glove: np.ndarray, values: np.ndarray, t_camera: np.ndarray,
                          offset_s: float, drift_ppm: float = 0.0) -> np.ndarray:
    """Glove ``values`` (n, k) sampled at ``t_glove`` (s, increasing), linearly interpolated at the glove
    times of camera timestamps ``t_camera``; NaN outside the glove recording."""
    t_glove = np.asarray(t_glove, float)
    v = np.asarray(values, float)
    tg = offset_s + (1.0 + 1e-6 * drift_ppm) * np.asarray(t_camera, float)
    out = np.full((len(tg), v.shape[1]), np.nan)
    inside = (tg >= t_glove[0]) & (tg <= t_glove[-1])
    if len(t_glove) < 2 or not inside.any():
        return out
    i = np.clip(np.searchsorted(t_glove, tg[inside], side="right") - 1, 0, len(t_glove) - 2)
    w = ((tg[inside] - t_glove[i]) / (t_glove[i + 1] - t_glove[i]))[:, None]
    out[inside] = v[i] * (1.0 - w) + v[i + 1] * w
    return out


def _standardise(x: np.ndarray) -> np.ndarray:
    m = np.nanmean(x, axis=0)
    s = np.nanstd(x, axis=0)
    return (x - m) / np.where(s > 0, s, 1.0)


def _lag_grid(max_offset: float, step: float) -> np.ndarray:
    """The lags searched: one glove sample apart, symmetric, both bounds ±max_offset included."""
    k = int(np.floor(max_offset / step + 1e-9))
    inner = np.arange(-k, k + 1) * step
    return np.unique(np.concatenate([[-max_offset], inner, [max_offset]]))


def _coarse_lag(t_glove, zg, t_cam, zc, max_offset: float, step: float, min_overlap: int) -> tuple[float, float, bool]:
    """Lag within ±max_offset maximising the mean (over fingers) Pearson correlation of the overlapping samples,
    its score, and whether it lies on the bound (the first or last lag searched: the peak may be beyond it)."""
    lags = _lag_grid(max_offset, step)
    best_lag, best, best_k = float("nan"), -np.inf, -1
    # blocks of lags keep the (lags x frames) matrices small
    for lo in range(0, len(lags), 512):
        L = lags[lo:lo + 512]
        tq = t_cam[None, :] + L[:, None]                    # (nL, N)
        inside = (tq >= t_glove[0]) & (tq <= t_glove[-1])
        score = np.zeros(len(L))
        used = np.zeros(len(L))
        for f in range(zc.shape[1]):
            c = zc[:, f]
            ok = inside & np.isfinite(c)[None, :]
            g = np.interp(tq, t_glove, zg[:, f])
            n = ok.sum(axis=1)
            cc = np.where(ok, c[None, :], 0.0)
            gg = np.where(ok, g, 0.0)
            with np.errstate(invalid="ignore", divide="ignore"):
                mc, mg = cc.sum(1) / n, gg.sum(1) / n
                cov = (cc * gg).sum(1) / n - mc * mg
                vc = (cc * cc).sum(1) / n - mc * mc
                vg = (gg * gg).sum(1) / n - mg * mg
                r = cov / np.sqrt(vc * vg)
            # at least half of this finger's camera samples (and MIN_FRAMES) inside the glove recording
            good = (n >= max(min_overlap, 0.5 * np.isfinite(c).sum())) & np.isfinite(r)
            score += np.where(good, r, 0.0)
            used += good
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(used == zc.shape[1], score / np.maximum(used, 1), -np.inf)
        k = int(np.argmax(mean))
        if mean[k] > best:
            best, best_lag, best_k = float(mean[k]), float(L[k]), lo + k
    return best_lag, best, best_k in (0, len(lags) - 1)


def fit_clock(t_glove: np.ndarray, sig_glove: np.ndarray, t_camera: np.ndarray, sig_camera: np.ndarray, *,
              max_offset: float = 30.0, drift: bool = True, min_motion: float = MIN_MOTION_M,
              fingers: tuple[str, ...] = FINGERS, segments: np.ndarray | None = None,
              max_drift_se_ppm: float = MAX_DRIFT_SE_PPM) -> ClockFit:
    """Fit the clock model of the module doc.  ``sig_*``: (n, F) tip-to-base distances (m), NaN when missing.

    A drift the session cannot determine (standard error above ``max_drift_se_ppm``: a session under a minute or
    two) is not kept: the fit is repeated with the drift held at 0 and its method says why (the pairing error that
    leaves, |drift| × half the session, is a few ms for real clocks' tens of ppm).

    ``segments`` (n_camera,) labels camera frames (e.g. by trial): each segment gets its own per-finger map,
    because how a glove calibration error bends the signal depends on the postures of that stretch."""
    from scipy.optimize import least_squares

    t_glove = np.asarray(t_glove, float)
    t_camera = np.asarray(t_camera, float)
    sg, sc = np.asarray(sig_glove, float), np.asarray(sig_camera, float)
    if len(t_glove) < 4:
        return ClockFit(np.nan, np.nan, np.nan, f"unobservable: {len(t_glove)} glove samples")
    finite_c = np.isfinite(sc)
    moving = [f for f in range(sc.shape[1])
              if finite_c[:, f].sum() >= MIN_FRAMES and np.nanstd(sc[:, f]) >= min_motion and np.nanstd(sg[:, f]) >= min_motion]
    if not moving:
        return ClockFit(np.nan, np.nan, np.nan, "unobservable: " + _why_no_finger(sc, sg, min_motion),
                        frames=int(finite_c.any(axis=1).sum()))
    zc = _standardise(sc[:, moving])
    zg = _standardise(sg[:, moving])
    dt = float(np.median(np.diff(t_glove)))
    n_frames = int(finite_c.any(axis=1).sum())
    lag, r0, at_bound = _coarse_lag(t_glove, zg, t_camera, zc, max_offset, dt, MIN_FRAMES)
    if not np.isfinite(lag):
        return ClockFit(np.nan, np.nan, np.nan, "unobservable: the camera frames never overlap the glove recording "
                        f"within ±{max_offset:g} s (raise --max-offset)", frames=n_frames)
    if at_bound:   # the correlation still rises toward the bound: the offset is at or beyond it, never reported
        small = f"; it is less than one glove sample, {dt * 1e3:.0f} ms" if max_offset < dt else ""
        return ClockFit(np.nan, np.nan, np.nan, f"unobservable: the best lag is at the search bound ({lag:+.3f} s of "
                        f"±{max_offset:g} s, correlation {r0:.3f}), so the offset is at or beyond --max-offset "
                        f"(raise --max-offset{small})", frames=n_frames)
    F = len(moving)
    # parametrised by the glove time at the middle of the camera recording: the offset at t_camera = 0 and the
    # drift would be strongly correlated
    tc0 = float(np.mean(t_camera))

    seg = np.zeros(len(t_camera), dtype=np.int64) if segments is None else np.unique(np.asarray(segments), return_inverse=True)[1]
    counts = np.bincount(seg)
    small = counts[seg] < MIN_SEGMENT_FRAMES   # segments too short for a map of their own share one
    if small.any():
        seg = np.where(small, -1, seg)
        seg = np.unique(seg, return_inverse=True)[1]
    n_seg = int(seg.max()) + 1 if len(seg) else 1

    V = POLY_DEGREE + 1

    def glove_at(x):
        d = x[1] if drift else 0.0
        tg = x[0] + (1 + 1e-6 * d) * (t_camera - tc0)
        return np.stack([np.interp(tg, t_glove, zg[:, f], left=np.nan, right=np.nan) for f in range(F)], axis=1)

    def model(x):
        """The camera signal predicted at clock x: per segment and finger the least-squares polynomial of the glove
        signal (variable projection: the maps are linear, so only the clock is searched)."""
        g = glove_at(x)
        out = np.full_like(zc, np.nan)
        for k in range(n_seg):
            rows = seg == k
            for f in range(F):
                ok = rows & np.isfinite(g[:, f]) & np.isfinite(zc[:, f])
                if ok.sum() <= V:
                    continue
                B = np.vander(g[ok, f], V, increasing=True)
                c, *_ = np.linalg.lstsq(B, zc[ok, f], rcond=None)
                rr = rows & np.isfinite(g[:, f])
                out[rr, f] = np.vander(g[rr, f], V, increasing=True) @ c
        return out

    def resid(x):
        r = zc - model(x)
        return np.where(np.isfinite(r), r, 0.0).ravel()

    steps = np.array([1e-4, 1.0])[: 2 if drift else 1]   # s, ppm: central differences well above float noise

    def jac(x):
        cols = []
        for i, h in enumerate(steps):
            e = np.zeros(len(x))
            e[i] = h
            cols.append((resid(x + e) - resid(x - e)) / (2 * h))
        return np.stack(cols, axis=1)

    x0 = np.array([tc0 + lag, 0.0]) if drift else np.array([tc0 + lag])
    # the refinement stays within the searched lags too (the glove time at tc0: tc0 + lag, |lag| <= max_offset)
    lo_b = np.array([tc0 - max_offset, -np.inf])[: len(x0)]
    hi_b = np.array([tc0 + max_offset, np.inf])[: len(x0)]
    res = least_squares(resid, x0, jac=jac, loss="soft_l1", f_scale=0.5, method="trf", max_nfev=100,
                        x_scale=np.array([dt, 10.0]) if drift else np.array([dt]), bounds=(lo_b, hi_b))
    x = res.x
    r = zc - model(x)
    ok = np.isfinite(r)
    n = int(ok.sum())
    # the maps' parameters count against the degrees of freedom too
    s2 = float(np.sum(r[ok] ** 2) / max(n - len(x) - n_seg * F * V, 1))
    d = float(x[1]) if drift else 0.0
    offset = float(x[0] - (1 + 1e-6 * d) * tc0)
    if res.active_mask[0] != 0 or not abs(offset) <= max_offset:
        return ClockFit(np.nan, np.nan, np.nan, f"unobservable: the refined offset runs into the search bound "
                        f"({offset:+.3f} s of ±{max_offset:g} s), so it is at or beyond --max-offset (raise --max-offset)",
                        frames=n_frames)
    try:
        cov = np.linalg.inv(res.jac.T @ res.jac) * s2
        # offset = m - (1 + 1e-6 d)·tc0: first-order propagation from (m, d)
        grad = np.zeros(len(x))
        grad[0] = 1.0
        if drift:
            grad[1] = -1e-6 * tc0
        offset_se = float(np.sqrt(max(grad @ cov @ grad, 0.0)))
        drift_se = float(np.sqrt(max(cov[1, 1], 0.0))) if drift else float("nan")
    except np.linalg.LinAlgError:
        offset_se, drift_se = float("nan"), float("nan")
    if drift and not drift_se <= max_drift_se_ppm:
        fixed = fit_clock(t_glove, sig_glove, t_camera, sig_camera, max_offset=max_offset, drift=False,
                          min_motion=min_motion, fingers=fingers, segments=segments)
        return dataclasses.replace(fixed, method=f"xcorr+refine (drift unobservable: s.e. {drift_se:.0f} ppm > "
                                                  f"{max_drift_se_ppm:g} ppm; held at 0)")
    g = glove_at(x)
    score = float(np.nanmean([_pearson(zc[:, f], g[:, f]) for f in range(F)]))
    return ClockFit(offset, d, score, "xcorr+refine" if drift else "xcorr+refine (no drift)", offset_se, drift_se,
                    int(np.isfinite(zc).any(axis=1).sum()), float(np.sqrt(np.mean(r[ok] ** 2))) if n else float("nan"),
                    tuple(fingers[m] for m in moving))


def _why_no_finger(sc: np.ndarray, sg: np.ndarray, min_motion: float) -> str:
    """Which condition no finger met (MIN_FRAMES camera frames, ``min_motion`` s.d. in the camera, in the glove)."""
    n = np.isfinite(sc).sum(axis=0)
    enough = n >= MIN_FRAMES
    with np.errstate(all="ignore"):
        sd_c = np.array([np.nanstd(sc[:, f]) if n[f] else 0.0 for f in range(sc.shape[1])])
        sd_g = np.array([np.nanstd(sg[:, f]) if np.isfinite(sg[:, f]).any() else 0.0 for f in range(sg.shape[1])])
    mm = 1e3 * min_motion
    if not enough.any():
        return (f"too few camera frames: at most {int(n.max()) if len(n) else 0} with a finger's fingertip seen, needs "
                f"{MIN_FRAMES} (the motion would suffice: fingertip-to-base s.d. up to {1e3 * np.max(sd_c, initial=0):.1f} mm)"
                if np.max(sd_c, initial=0) >= min_motion else
                f"too few camera frames ({int(n.max()) if len(n) else 0} with a fingertip, needs {MIN_FRAMES}) and too "
                f"little motion (fingertip-to-base s.d. up to {1e3 * np.max(sd_c, initial=0):.1f} mm, needs {mm:.0f} mm)")
    cam_ok = enough & (sd_c >= min_motion)
    if not cam_ok.any():
        return (f"too little motion in the camera: fingertip-to-base s.d. up to {1e3 * sd_c[enough].max():.1f} mm over "
                f"{int(n.max())} frames, needs {mm:.0f} mm")
    return (f"too little motion in the glove: fingertip-to-base s.d. up to {1e3 * sd_g[cam_ok].max():.1f} mm (FK of the "
            f"glove) on the fingers the camera sees move, needs {mm:.0f} mm")


def _pearson(a: np.ndarray, b: np.ndarray) -> float:
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3:
        return float("nan")
    return float(np.corrcoef(a[ok], b[ok])[0, 1])


# --------------------------------------------------------------------------- tables
def finger_bases(model) -> np.ndarray:
    return np.array([model.finger_bases()[f] for f in model.fingers])


def subject_model(base, lengths: dict | None):
    """``base`` scaled to a subject's finger lengths (m; missing or non-finite fingers keep the base's)."""
    L = {f: v for f, v in (lengths or {}).items() if f in base.fingers and np.isfinite(v)}
    return base.scaled(L) if L else base


def camera_tips(fingertips, fingers) -> np.ndarray:
    """(n, F, 3) fingertip positions of a fingertips table (hand frame, m; NaN when missing)."""
    cols = [[f"{f}_tip_{c}" for c in "xyz"] for f in fingers]
    out = np.full((len(fingertips), len(fingers), 3), np.nan)
    for i, c in enumerate(cols):
        if all(x in fingertips.columns for x in c):
            out[:, i] = fingertips[c].to_numpy(dtype=float)
    return out


def sync_sessions(glove, fingertips, lengths: dict, *, max_offset: float = 30.0, drift: bool = True,
                  source: str = "fingertips/"):
    """The ``sync`` table: one row per glove recording (subject, session, trial) aligned with the camera
    frames of its session.  ``glove``: the glove table (t, human24 joints); ``fingertips``: the fingertips
    table (t on the camera clock); ``lengths``: subject -> finger -> m (the subjects table)."""
    import pandas as pd

    from handpipe.schemas import HUMAN24_JOINTS
    from handpipe.stages.handmodel import load_hand

    human = load_hand("human24")
    rows = []
    cam_groups = {k: g for k, g in fingertips.groupby(["subject", "session"], sort=True, observed=True)}
    for (subj, sess, trial), g in glove.groupby(["subject", "session", "trial"], sort=True, observed=True):
        cam = cam_groups.get((subj, sess))
        tips = camera_tips(cam, human.fingers) if cam is not None else np.zeros((0, len(human.fingers), 3))
        seen = np.isfinite(tips).all(axis=2).any(axis=1)
        if cam is None or not seen.any() or not np.isfinite(cam["t"].to_numpy(float)).any():
            raise InputError(f"{source}: expected camera frames with fingertips and timestamps for subject {subj} session {sess} "
                             f"(to align glove recording {trial} with), found {0 if cam is None else int(seen.sum())}; "
                             "ingest the session's RGB-D frames (handpipe ingest rgbd) into the same dataset")
        cam = cam[seen & np.isfinite(cam["t"].to_numpy(float))].sort_values("t")
        g = g.sort_values("t")
        model = subject_model(human, lengths.get(subj))
        bases = finger_bases(model)
        sig_g = tip_base_distance(model.fingertips(g[list(HUMAN24_JOINTS)].to_numpy(float)), bases)
        sig_c = tip_base_distance(camera_tips(cam, model.fingers), bases)
        segs = cam["trial"].astype(str).to_numpy() if "trial" in cam.columns else None
        fit = fit_clock(g["t"].to_numpy(float), sig_g, cam["t"].to_numpy(float), sig_c, max_offset=max_offset, drift=drift,
                        segments=segs)
        rows.append({"subject": subj, "session": sess, "glove_trial": trial, "offset_s": fit.offset_s, "drift_ppm": fit.drift_ppm,
                     "score": fit.score, "method": fit.method, "offset_se_s": fit.offset_se_s, "drift_se_ppm": fit.drift_se_ppm,
                     "camera_frames": fit.frames, "residual": fit.residual})
    return pd.DataFrame(rows)
