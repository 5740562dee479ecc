"""Keypoint records → the keypoints, palm_pose, fingertips, subjects and subject_bones tables (+ quarantine).

Steps (all vectorised over frames):
1. Rows the source marks as "no hand" (DexYCB all −1, InterHand joint_valid all false), hands whose joints
   are all zero or all missing, and rows missing a palm point (wrist, index / middle / little MCP: the hand
   frame needs them) are quarantined with the reason.  A missing non-palm joint stays NaN (confidence 0).
   So are duplicate frames, infinite timestamps and timestamps going backwards along a recording (in frame order).
2. Left hands are mirrored into the right-hand convention (``mirrored = True``); the hand frame of every
   row (``handframe.hand_frames``) gives the hand-frame coordinates.
3. Per subject the median of every bone over its frames; a frame with a bone longer than 2× that median
   is quarantined (a tracker that jumped to another finger or hand), never corrected.
4. Finger scaling (Ficuciello et al.: per-finger length ratios): the factor of a finger is the sum of its
   median bones from the MCP (thumb: the CMC) to the tip over the same bones of the hand model at zero;
   the finger length the scaling step uses is that factor times the model's own finger length.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import pandas as pd

from handpipe.schemas import FINGERS, KeypointLayout
from handpipe.schemas.errors import InputError

from ..handmodel import HandModel
from ..rgbd.palm import rotation_to_quaternion
from .fk import keypoints21
from .formats import Records
from .handframe import bone_lengths, hand_frames

BONE_FACTOR = 2.0          # a bone longer than this times the subject's median quarantines the frame
BONE_RANGE_M = (3e-3, 0.2)  # plausible median bone lengths of a human hand (catches unit mix-ups)


@dataclass
class KeypointTables:
    tables: dict[str, pd.DataFrame]
    summary: dict[str, Any]
    warnings: list[str] = field(default_factory=list)
    # (subject, session, trial) of every row read, kept or quarantined: the recordings an incremental ingest replaces
    recordings: set[tuple[str, str, str]] = field(default_factory=set)


def finger_bones(layout: KeypointLayout) -> dict[str, list[int]]:
    """finger → indices (into layout.bones) of its bones from the first joint after the wrist's child to the tip."""
    out: dict[str, list[int]] = {}
    for b, (p, c) in enumerate(layout.bones):
        f = layout.fingers[c]
        if f is not None and layout.parents[p] >= 0:  # skip the palm bone (wrist → first joint of the finger)
            out.setdefault(f, []).append(b)
    return out


def scale_factors(bones_med: np.ndarray, model: HandModel, layout: KeypointLayout) -> dict[str, float]:
    """finger → measured / model length of its bones distal of the palm (see the module docstring)."""
    mb = bone_lengths(keypoints21(model, np.zeros(model.n_joints), layout), layout)[0]
    out = {}
    for f, idx in finger_bones(layout).items():
        m, own = np.nansum(bones_med[idx]), float(mb[idx].sum())
        out[f] = float(m / own) if np.isfinite(bones_med[idx]).all() and own > 0 else float("nan")
    return out


def _quarantine_row(rec: Records, i: int, reason: str) -> tuple:
    ids = ", ".join(f"{c}={rec.ids[c][i]}" for c in ("subject", "trial", "frame", "hand") if rec.ids[c][i] is not None)
    return (rec.source[i], int(rec.record[i]), reason, ids[:200])


def build_tables(rec: Records, layout: KeypointLayout, model: HandModel, *, subject: str | None = None,
                 session: str | None = None, hand: str | None = None, rate: float | None = None,
                 hand_model_name: str = "human24") -> KeypointTables:
    n = rec.n
    xyz = np.array(rec.xyz, float)
    conf = np.array(rec.conf, float)
    missing = ~np.isfinite(xyz).all(axis=2)
    conf[missing] = 0.0
    quarantine = list(rec.quarantine)
    bad = np.zeros(n, bool)
    reasons: list[str | None] = list(rec.absent)
    palm_idx = [layout.index(layout.palm[k]) for k in ("origin", "y_towards", "x_from", "x_to")]
    with np.errstate(invalid="ignore"):
        all_zero, all_m1 = (xyz == 0).all(axis=(1, 2)), (xyz == -1).all(axis=(1, 2))
    no_palm = missing[:, palm_idx].any(axis=1)
    marked = np.array([r is not None for r in reasons], bool)
    for i in np.flatnonzero(~marked & (missing.all(axis=1) | all_zero | all_m1 | no_palm)):  # only the rejected rows
        if missing[i].all():
            reasons[i] = "no hand: every joint is missing (NaN)"
        elif all_zero[i]:
            reasons[i] = "no hand: every joint is 0"
        elif all_m1[i]:
            reasons[i] = "no hand: every joint is -1"
        else:
            lost = [layout.names[k] for k in palm_idx if missing[i, k]]
            reasons[i] = f"palm point(s) {', '.join(lost)} missing: the hand frame needs wrist, index, middle and little MCP"
    for i, r in enumerate(reasons):
        if r is not None:
            bad[i] = True
            quarantine.append(_quarantine_row(rec, i, r))

    # ids
    sides = np.array([hand or rec.ids["hand"][i] or "right" for i in range(n)], dtype=object)
    subj = np.array([rec.ids["subject"][i] or subject or "S01" for i in range(n)], dtype=object)
    sess = np.array([rec.ids["session"][i] or session or "1" for i in range(n)], dtype=object)
    trial = np.array([str(rec.ids["trial"][i]) for i in range(n)], dtype=object)
    frame = np.array([int(rec.ids["frame"][i]) for i in range(n)], dtype=np.int64)
    # both hands in one trial: the left-hand rows become their own trial (ids stay unique per frame)
    both = pd.DataFrame({"s": subj, "e": sess, "t": trial, "h": sides}).groupby(["s", "e", "t"])["h"].transform("nunique").to_numpy() > 1
    trial = np.where(both & (sides == "left"), trial.astype(str) + "-left", trial).astype(object)
    t = np.array([np.nan if rec.ids["t"][i] is None else float(rec.ids["t"][i]) for i in range(n)])
    if rate:
        t = np.where(np.isfinite(t), t, frame / float(rate))
    mirrored = sides == "left"

    # duplicates of (subject, session, trial, frame): the first row is kept
    key = pd.DataFrame({"s": subj, "e": sess, "t": trial, "f": frame})
    dup = key.duplicated(keep="first").to_numpy() & ~bad
    for i in np.flatnonzero(dup):
        quarantine.append(_quarantine_row(rec, i, f"duplicate of an earlier row for frame {frame[i]} of trial {trial[i]}"))
    bad |= dup

    # timestamps (as ingest glove checks them): t is a finite number or unknown (NaN); along each recording, in frame
    # order, a t below the latest t of its earlier frames goes backwards (its row is quarantined, the others kept)
    inf_t = np.isinf(t) & ~bad
    for i in np.flatnonzero(inf_t):
        quarantine.append(_quarantine_row(rec, i, f"expected a finite timestamp, found t={t[i]}"))
    bad |= inf_t
    timed = np.flatnonzero(~bad & np.isfinite(t))
    if timed.size > 1:
        g = pd.DataFrame({"s": subj[timed], "e": sess[timed], "r": trial[timed], "f": frame[timed], "t": t[timed],
                          "i": timed}).sort_values(["s", "e", "r", "f"], kind="stable")
        keys = [g["s"], g["e"], g["r"]]
        prev = g.groupby(keys)["t"].cummax().groupby(keys).shift().to_numpy(float)
        back = g["t"].to_numpy(float) < prev   # NaN (a recording's first timed frame) compares False
        for i, f, ti, pi in zip(g["i"].to_numpy()[back], g["f"].to_numpy()[back], g["t"].to_numpy()[back], prev[back]):
            quarantine.append(_quarantine_row(rec, i, f"expected timestamps not going backwards, found t={ti:.6f} s at "
                                              f"frame {f} after {pi:.6f} s"))
            bad[i] = True

    # a coordinate like 1e300 overflows to inf here: its bones fail the length check below (quarantined with the
    # reason), so numpy's overflow warnings would only be noise on stderr
    with np.errstate(over="ignore", invalid="ignore"):
        hf = hand_frames(xyz, mirrored, layout)
        bones = bone_lengths(xyz, layout)
    # per-subject medians over the frames kept so far, then the bone-length check
    med: dict[str, np.ndarray] = {}
    warnings: list[str] = []
    for s in pd.unique(subj[~bad]):
        rows = np.flatnonzero((subj == s) & ~bad)
        m = np.nanmedian(bones[rows], axis=0) if rows.size else np.full(bones.shape[1], np.nan)
        mm = float(np.nanmedian(m)) if np.isfinite(m).any() else float("nan")
        if np.isfinite(mm) and not (BONE_RANGE_M[0] <= mm <= BONE_RANGE_M[1]):
            hint = "units=mm" if mm > BONE_RANGE_M[1] else "units=m"
            raise InputError(f"{rec.source[rows[0]]}: expected hand bones of {BONE_RANGE_M[0] * 1e3:g}–{BONE_RANGE_M[1] * 1e3:g} mm "
                             f"(subject {s}), found a median bone of {mm * 1e3:.4g} mm; are the units right? (pass {hint})", param="units")
        med[s] = m
    for s, m in med.items():
        rows = np.flatnonzero((subj == s) & ~bad)
        over = bones[rows] > BONE_FACTOR * m[None]
        for k in np.flatnonzero(over.any(axis=1)):
            b = int(np.argmax(np.where(over[k], bones[rows[k]] / m, 0)))
            p, c = layout.bones[b]
            quarantine.append(_quarantine_row(rec, rows[k], f"implausible hand: bone {layout.names[p]}→{layout.names[c]} "
                                              f"{bones[rows[k], b] * 1e3:.1f} mm is over {BONE_FACTOR:g}× the subject's "
                                              f"median {m[b] * 1e3:.1f} mm"))
            bad[rows[k]] = True
    # medians again without the implausible frames
    for s in list(med):
        rows = np.flatnonzero((subj == s) & ~bad)
        med[s] = np.nanmedian(bones[rows], axis=0) if rows.size else np.full(bones.shape[1], np.nan)

    keep = np.flatnonzero(~bad)
    order = keep[np.lexsort((frame[keep], trial[keep].astype(str), sess[keep].astype(str), subj[keep].astype(str)))]
    ids = pd.DataFrame({"subject": subj[order], "session": sess[order], "trial": trial[order], "frame": frame[order]})
    ids["sample"] = ids.groupby("subject").cumcount().astype(np.int64)
    ids["t"] = t[order]
    extra = {c: [rec.ids[c][i] for i in order] for c in ("grasp", "object", "phase")}

    H = hf.hand_xyz[order]
    # palm residual: RMS distance of the palm points from the subject's median palm (hand frame)
    palm_res = np.full(len(order), np.nan)
    for s in pd.unique(ids["subject"]):
        r = np.flatnonzero(ids["subject"].to_numpy() == s)
        tmpl = np.nanmedian(H[r][:, palm_idx], axis=0)
        palm_res[r] = np.sqrt(np.mean(np.sum((H[r][:, palm_idx] - tmpl) ** 2, axis=2), axis=1))

    kp = ids[["subject", "session", "trial", "frame", "sample", "t"]].copy()
    kp["hand"] = sides[order].astype(str)
    kp["mirrored"] = mirrored[order]
    kp["src_frame"] = [rec.src_frame[i] for i in order]
    kp["source"] = [rec.source[i] for i in order]
    kp["record"] = np.array([rec.record[i] for i in order], dtype=np.int64)
    for c in ("grasp", "object", "phase"):
        kp[c] = extra[c]
    cols = {}
    src = xyz[order]
    cf = conf[order]
    for j, name in enumerate(layout.names):
        for a, k in zip("xyz", range(3)):
            cols[f"{name}_{a}"] = H[:, j, k]
        for a, k in zip("xyz", range(3)):
            cols[f"{name}_src_{a}"] = src[:, j, k]
        cols[f"{name}_conf"] = cf[:, j]
    kp = pd.concat([kp, pd.DataFrame(cols)], axis=1)

    quat = rotation_to_quaternion(hf.R[order])
    pp = ids[["subject", "session", "trial", "frame", "sample"]].copy()
    for k, c in enumerate(("qw", "qx", "qy", "qz")):
        pp[c] = quat[:, k]
    for k, c in enumerate(("tx", "ty", "tz")):
        pp[c] = hf.t[order][:, k]
    pp["residual_m"] = palm_res
    pp["n_points"] = np.int64(len(palm_idx))
    pp["method"] = "keypoints"
    pp["status"] = "ok"

    tips = layout.tips
    ft = ids[["subject", "session", "trial", "frame", "sample", "t"]].copy()
    ft["grasp"], ft["object"] = extra["grasp"], extra["object"]
    ft["open_hand"] = False
    for f in FINGERS:
        for a, k in zip("xyz", range(3)):
            ft[f"{f}_tip_{a}"] = H[:, tips[f], k]
    for f in FINGERS:
        c = cf[:, tips[f]]
        ft[f"{f}_tip_conf"] = np.where(np.isfinite(c), c, np.where(np.isfinite(H[:, tips[f]]).all(axis=1), 1.0, 0.0))
    ft["palm_residual_m"] = palm_res

    subj_rows, bone_rows = [], []
    own = model.finger_lengths()
    n_frames = ids.groupby("subject").size()
    for s in pd.unique(ids["subject"]):
        m = med[s]
        k = scale_factors(m, model, layout)
        row = {"subject": s}
        for f in FINGERS:
            row[f"{f}_length_m"] = k.get(f, np.nan) * own[f] if f in own else np.nan
        row.update({"calibrated": bool(np.isfinite([k.get(f, np.nan) for f in FINGERS]).all()), "hand_model": hand_model_name,
                    "open_hand_trial": None, "open_hand_frames": np.int64(0), "calib_residual_m": np.nan})
        for c in ("mount_qw", "mount_qx", "mount_qy", "mount_qz", "mount_tx", "mount_ty", "mount_tz"):
            row[c] = np.nan
        subj_rows.append(row)
        b = {"subject": s, "hand_model": hand_model_name, "frames": np.int64(n_frames[s])}
        for f in FINGERS:
            b[f"{f}_scale"] = k.get(f, np.nan)
        for bi, (_, c) in enumerate(layout.bones):
            b[f"{layout.names[c]}_bone_m"] = m[bi]
        bone_rows.append(b)

    q = pd.DataFrame(quarantine, columns=["source", "line", "reason", "content"])
    q["line"] = q["line"].astype("Int64")
    n_mir = int(kp["mirrored"].sum())
    summary = {"rows": n, "frames": len(kp), "subjects": len(subj_rows), "quarantined": len(q),
               "mirrored": n_mir, "missing_joints": int(missing[order].sum()),
               "palm_residual_median_m": float(np.nanmedian(palm_res)) if len(palm_res) else float("nan")}
    recordings = {(str(a), str(b), str(c)) for a, b, c in zip(subj, sess, trial)}
    return KeypointTables({"keypoints": kp, "palm_pose": pp, "fingertips": ft, "subjects": pd.DataFrame(subj_rows),
                           "subject_bones": pd.DataFrame(bone_rows), "keypoints_quarantine": q}, summary, warnings,
                          recordings)


def bone_columns(layout: KeypointLayout) -> Sequence[str]:
    return [f"{layout.names[c]}_bone_m" for _, c in layout.bones]
