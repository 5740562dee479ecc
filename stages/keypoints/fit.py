"""Joint angles of a hand model from 3D keypoints: batched IK of the subject-scaled model on all keypoints.

Per subject the model is scaled to the subject's finger lengths (``subjects`` table, Ficuciello et al.).
Stage 1: its *keypoint model* (``fk.keypoint_model``: one chain per keypoint) is solved by the batched
damped least-squares solver of ``stages.retarget`` (``solve_sequence``: warm starts along each trial, the
model's limits and couplings kept; every finger is one group, so its MCP/PIP/DIP/tip keypoints are fitted
together) in the keypoint hand frame.  Stage 2 (``rounds`` − 1 solves): all 21 keypoints on the
*floating-palm* model (``fk.floating_keypoint_model``: six more joints move the whole hand), started from
stage 1 — the hand frame built from four keypoints differs from the model's wherever the CMC joints bend
and carries those four points' noise; the floating palm fits it from every keypoint.

Sequences: with ``smooth_hz`` > 0 the hand-frame keypoints of every trial with a regular clock are
low-passed first (2nd-order Butterworth, zero phase) — per-frame keypoints of trackers jitter by a few
mm, which on 15–25 mm distal phalanges is several degrees of joint angle per frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np
import pandas as pd

from handpipe.schemas import FINGERS, WRIST_JOINTS, KeypointLayout, load_keypoint_layout

from ..handmodel import HandModel
from ..retarget import sequence_keys, solve_ik, solve_sequence
from .fk import FLOATING_JOINTS, floating_keypoint_model, keypoint_model, movable_keypoints

MIN_SMOOTH_FRAMES = 12


@dataclass
class FitSettings:
    smooth_hz: float = 4.0     # low-pass cut-off of the keypoints along a trial (0: off)
    rounds: int = 2            # IK solves: 1 = fingers in the keypoint hand frame; 2+ = then on the floating palm
    max_iter: int = 8          # solver iterations per finger group and solve (warm starts converge in 3-5)
    tol: float = 5e-3          # m: IK "reached" threshold (restarts below it stop early)


def keypoint_array(df: pd.DataFrame, layout: KeypointLayout) -> np.ndarray:
    """The hand-frame keypoints (N, 21, 3) of a keypoints table."""
    return np.stack([df[[f"{n}_{a}" for a in "xyz"]].to_numpy(float) for n in layout.names], axis=1)


def smooth_trials(P: np.ndarray, seq: np.ndarray, t: np.ndarray, cutoff_hz: float) -> tuple[np.ndarray, int]:
    """Zero-phase low-pass of (N, J, 3) along each trial (rows of a trial consecutive, in frame order).

    Only trials with ≥ MIN_SMOOTH_FRAMES frames, finite and regular time stamps (steps within 50 % of their
    median) and a sampling rate above 2.5 × the cut-off are filtered; a coordinate with a gap (NaN) in the
    trial is left as it is.  Returns the array and the number of trials filtered."""
    from scipy.signal import butter, filtfilt

    out = P.copy()
    done = 0
    starts = np.flatnonzero(np.r_[True, seq[1:] != seq[:-1]])
    ends = np.r_[starts[1:], len(seq)]
    for a, b in zip(starts, ends):
        if b - a < MIN_SMOOTH_FRAMES or not np.isfinite(t[a:b]).all():
            continue
        dt = np.diff(t[a:b])
        step = float(np.median(dt))
        if step <= 0 or np.any(np.abs(dt - step) > 0.5 * step):
            continue
        fs = 1.0 / step
        if fs <= 2.5 * cutoff_hz:
            continue
        X = out[a:b].reshape(b - a, -1)
        ok = np.isfinite(X).all(axis=0)
        bb, aa = butter(2, cutoff_hz / (fs / 2.0))
        X[:, ok] = filtfilt(bb, aa, X[:, ok], axis=0)
        out[a:b] = X.reshape(b - a, *P.shape[1:])
        done += 1
    return out, done


def fit_subject(model: HandModel, P: np.ndarray, seq: np.ndarray | None, layout: KeypointLayout,
                settings: FitSettings, progress: Callable[[int], None] | None = None):
    """IK of the (already scaled) ``model`` on hand-frame keypoints P (N, 21, 3).

    First the fingers alone in the keypoint hand frame (warm-started along each trial), then all 21
    keypoints at once on the floating-palm model from that solution (``rounds - 1`` solves): the hand frame
    built from four keypoints differs from the model's frame wherever the CMC joints bend and carries the
    noise of those four points; the floating palm fits it from every keypoint.  Returns q (N, n_joints),
    the palm correction (N, 6), FK keypoints (N, 21, 3) of the solution in the hand frame, iterations (N,)."""
    km = keypoint_model(model, layout)
    mov = movable_keypoints(model, layout)
    idx = [layout.index(n) for n in mov]
    kw = dict(tol=settings.tol, max_iter=settings.max_iter)
    r = solve_sequence(km, P[:, idx], mov, seq, progress=progress, **kw)
    q = np.hstack([r.q, np.zeros((len(P), len(FLOATING_JOINTS)))])
    iters = r.iterations.copy()
    fl = floating_keypoint_model(model, layout)
    for _ in range(max(settings.rounds, 1) - 1):
        rr = solve_ik(fl, P, layout.names, q, restarts=0, **kw)
        q = rr.q
        iters += rr.iterations
    n = model.n_joints
    return q[:, :n], q[:, n:], fl.fingertips(q), iters


def fit_hand_model(kp: pd.DataFrame, lengths: Mapping[str, Mapping[str, float]], model: HandModel,
                   settings: FitSettings | None = None, layout: KeypointLayout | None = None,
                   progress: Callable[[int], None] | None = None) -> tuple[pd.DataFrame, dict]:
    """keypoints table (hand frame) + per-subject finger lengths → the hand_model table and a summary."""
    settings = settings or FitSettings()
    layout = layout or load_keypoint_layout()
    kp = kp.sort_values(["subject", "session", "trial", "frame"], kind="stable").reset_index(drop=True)
    N = len(kp)
    P = keypoint_array(kp, layout)
    seq = sequence_keys(kp)
    t = kp["t"].to_numpy(float)
    smoothed = 0
    if settings.smooth_hz > 0 and seq is not None:
        P, smoothed = smooth_trials(P, seq, t, settings.smooth_hz)
    q = np.full((N, model.n_joints), np.nan)
    palm = np.full((N, len(FLOATING_JOINTS)), np.nan)
    fk_all = np.full_like(P, np.nan)
    iters = np.zeros(N, dtype=np.int64)
    subj = kp["subject"].astype(str).to_numpy()
    unscaled = []
    for s in pd.unique(subj):
        rows = np.flatnonzero(subj == s)
        L = {f: v for f, v in (lengths.get(s) or {}).items() if f in model.fingers and np.isfinite(v)}
        if len(L) < len(model.fingers):
            unscaled.append(str(s))
        h = model.scaled(L) if L else model
        qs, palm[rows], fk_all[rows], iters[rows] = fit_subject(h, P[rows], None if seq is None else seq[rows], layout,
                                                                 settings, progress)
        q[rows] = qs
    # a finger with a missing keypoint is not fitted: its joints are NaN, named in 'estimated'
    names = list(model.joint_names)
    lost = np.zeros((N, model.n_joints), bool)
    for ch in model.chains:
        kps = [i for i, f in enumerate(layout.fingers) if f == ch.finger]
        gone = ~np.isfinite(P[:, kps]).all(axis=(1, 2))
        for v in ch.vars:
            lost[:, v] |= gone
    q[lost] = np.nan
    d = np.linalg.norm(fk_all - P, axis=2) if N else np.zeros((0, layout.n))
    non_root = [i for i, p in enumerate(layout.parents) if p >= 0]
    tips = layout.tips
    out = kp[["subject", "session", "trial", "frame", "t", "grasp", "object", "phase"]].copy()
    for j, n in enumerate(names):
        out[n] = q[:, j]
    for n in WRIST_JOINTS:
        out[n] = np.nan
    out["estimated"] = [",".join(names[j] for j in np.flatnonzero(r)) or None for r in lost]
    out["source"] = "keypoints"
    out["sample"] = kp["sample"].to_numpy(np.int64)
    with np.errstate(invalid="ignore"):
        out["residual_m"] = np.sqrt(np.nanmean(d[:, non_root] ** 2, axis=1)) if N else []
        tip_d = d[:, [tips[f] for f in FINGERS]]
        out["tip_residual_m"] = np.sqrt(np.nanmean(tip_d ** 2, axis=1)) if N else []
    out["iterations"] = iters
    for k, f in enumerate(FINGERS):
        out[f"{f}_tip_err_m"] = tip_d[:, k]
    tip_all = tip_d[np.isfinite(tip_d)]
    summary = {"frames": N, "subjects": int(len(pd.unique(subj))), "trials_smoothed": smoothed,
               "smooth_hz": settings.smooth_hz, "rounds": settings.rounds,
               "residual_median_m": float(np.nanmedian(out["residual_m"])) if N else float("nan"),
               "tip_residual_median_m": float(np.median(tip_all)) if tip_all.size else float("nan"),
               "tip_residual_p95_m": float(np.percentile(tip_all, 95)) if tip_all.size else float("nan"),
               "unscaled_subjects": unscaled, "frames_with_unfitted_fingers": int(lost.any(axis=1).sum())}
    return out, summary
