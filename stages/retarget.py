"""Retargeting at table level: human fingertips / keypoints → robot joint tables (SPEC §5, §7).

The solver itself is ``stages/ik.py``; this module turns tables into targets (frames, per-subject scaling,
open-hand alignment), runs the solver and builds the retarget table with its fidelity columns.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from .handmodel import HandModel, manipulability
from .ik import IKResult, sequence_positions, solve_ik, solve_sequence  # noqa: F401  (public solver API)
from .rigid import kabsch

def finger_manipulability(hand: HandModel, q: np.ndarray, fingers: Sequence[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """finger → (σ1, σ2) of its translational Jacobian w.r.t. the independent joints that move it (SPEC §10).

    Joints shared with other fingers (a palm slide, a wrist) are left out when the finger has at least three
    joints of its own, as the DexCo paper does for its palm joint q1; otherwise all of its joints count."""
    out = {}
    shared = {}
    for ch in hand.chains:
        for v in ch.vars.tolist():
            shared[v] = shared.get(v, 0) + 1
    for f in fingers:
        ch = hand.chain(f)
        own = np.array([v for v in ch.vars.tolist() if shared[v] == 1], dtype=int)
        v = own if len(own) >= 3 else ch.vars
        _, J = hand._chain_fk_jac(ch, q, v)
        out[f] = manipulability(J)
    return out


# --------------------------------------------------------------------------- joint-to-joint mapping
def joint_map(q_src: np.ndarray, src_names: Sequence[str], mapping: Mapping[str, Mapping], hand: HandModel) -> np.ndarray:
    """The DEXMART paper's baseline: robot joints as a linear map of human joints, q_r = A·q_h + b, clipped to limits.

    ``mapping``: robot joint → {"terms": {human joint: coefficient}, "offset": rad}; robot joints not listed stay at
    zero (clipped into the limits)."""
    src = {n: i for i, n in enumerate(src_names)}
    A = np.zeros((hand.n_joints, len(src_names)))
    b = np.zeros(hand.n_joints)
    for rj, spec in mapping.items():
        if rj not in hand.joint_names:
            raise KeyError(rj)
        i = hand.joint_names.index(rj)
        for hj, c in spec.get("terms", {}).items():
            A[i, src[hj]] = float(c)
        b[i] = float(spec.get("offset", 0.0))
    q = np.asarray(q_src, float) @ A.T + b
    return np.clip(q, hand.lower, hand.upper)


# --------------------------------------------------------------------------- table level (DataFrames in, DataFrames out)
ID_COLUMNS = ("subject", "sample", "session", "trial", "frame", "grasp", "object")


def tip_columns(df, fingers: Sequence[str] = ("thumb", "index", "middle", "ring", "little")) -> list[str]:
    """Fingers with all three ``{finger}_tip_x/_y/_z`` columns in ``df``."""
    return [f for f in fingers if all(f"{f}_tip_{a}" in df.columns for a in "xyz")]


def tips_array(df, fingers: Sequence[str]) -> np.ndarray:
    return np.stack([df[[f"{f}_tip_{a}" for a in "xyz"]].to_numpy(dtype=float) for f in fingers], axis=1)


def fingertips_from_joints(hand: HandModel, q: np.ndarray, subjects: np.ndarray,
                           lengths: Mapping[str, Mapping[str, float]] | None) -> np.ndarray:
    """FK of the (per-subject scaled) model: glove joint angles → fingertips (N, F, 3) in the hand frame."""
    out = np.empty((len(q), len(hand.fingers), 3))
    for s in np.unique(subjects):
        rows = np.flatnonzero(subjects == s)
        L = (lengths or {}).get(s)
        h = hand.scaled({f: v for f, v in L.items() if f in hand.fingers and np.isfinite(v)}) if L else hand
        out[rows] = h.fingertips(q[rows])
    return out


def lengths_from_open_hand(hand: HandModel, tips_open: np.ndarray, fingers: Sequence[str]) -> dict[str, float]:
    """Per-finger lengths that make the scaled ``hand`` at zero best match measured open-hand fingertips
    (F, 3): the scale factor along the base→tip direction, k = (t − b)·(t0 − b)/|t0 − b|² (least squares)."""
    base = hand.finger_bases()
    tip0 = hand.fingertips(np.zeros((1, hand.n_joints)))[0]
    own = hand.finger_lengths()
    out = {}
    for i, f in enumerate(fingers):
        fi = hand.fingers.index(f)
        d0 = tip0[fi] - base[f]
        t = tips_open[i]
        if not np.all(np.isfinite(t)) or not np.any(d0):
            continue
        k = float(np.dot(t - base[f], d0) / np.dot(d0, d0))
        if k > 0:
            out[f] = k * own[f]
    return out


def sequence_keys(df) -> np.ndarray | None:
    """Trial label per row for warm starts (rows must be sorted by it then frame); None without a frame column."""
    if "frame" not in df.columns:
        return None
    keys = [c for c in ("subject", "session", "trial") if c in df.columns]
    return df[keys].astype(str).agg("\x1f".join, axis=1).to_numpy() if keys else np.zeros(len(df))


@dataclass
class FrameMap:
    """Reference-hand frame → robot-hand frame for fingertip targets: one rigid transform for the hand
    (SPEC §5's open-hand match) and, with per-finger alignment, a similarity per finger instead."""

    R: np.ndarray                     # (3, 3) whole-hand rotation
    t: np.ndarray                     # (3,)
    rms: float                        # open-hand match residual of the whole-hand transform (m)
    fingers: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)  # f → (M, b_ref, b_rob)

    def apply(self, targets: np.ndarray, finger_names: Sequence[str]) -> np.ndarray:
        out = targets @ self.R.T + self.t
        for j, f in enumerate(finger_names):
            if f in self.fingers:
                M, b_ref, b_rob = self.fingers[f]
                out[..., j, :] = (targets[..., j, :] - b_ref) @ M.T + b_rob
        return out


def finger_frame(hand: HandModel, finger: str) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(base, frame, length) of one finger: frame columns x = base → tip with all joints at zero (the
    open finger), y = the way the tip curls (towards its position at mid-range of the joint limits,
    made orthogonal to x), z = x × y; None when the finger does not curl away from its open line."""
    i = hand.fingers.index(finger)
    b = hand.finger_bases()[finger]
    x = hand.fingertips(hand.zero()[None])[0, i] - b
    length = float(np.linalg.norm(x))
    if length <= 0:
        return None
    x = x / length
    y = hand.fingertips(hand.mid()[None])[0, i] - b
    y = y - (y @ x) * x
    ny = float(np.linalg.norm(y))
    if ny < 0.05 * length:
        return None
    y = y / ny
    return b, np.stack([x, y, np.cross(x, y)], axis=1), length


def finger_alignment(reference: HandModel, robot: HandModel, fingers: Sequence[str]) -> dict[str, tuple]:
    """Per finger, the similarity p_robot = M·(p_ref − b_ref) + b_rob that puts the reference finger's
    base on the robot finger's, its open line on the robot's open line (lengths scaled) and its curl
    on the robot's curl: M = s·F_rob·F_refᵀ.  The open hands then coincide finger by finger, where
    one rigid transform for the hand leaves every difference in finger-base layout as target error."""
    out = {}
    for f in fingers:
        if f not in reference.fingers or f not in robot.fingers:
            continue
        a, b = finger_frame(reference, f), finger_frame(robot, f)
        if a is None or b is None:
            continue
        (b_ref, F_ref, l_ref), (b_rob, F_rob, l_rob) = a, b
        out[f] = ((l_rob / l_ref) * F_rob @ F_ref.T, b_ref, b_rob)
    return out


def subject_robot(robot: HandModel, reference: HandModel | None, L: Mapping[str, float] | None,
                  fingers: Sequence[str], per_finger: bool = False) -> tuple[HandModel, FrameMap]:
    """The robot scaled to a subject's finger lengths and the map reference frame → robot frame."""
    L = {f: v for f, v in (L or {}).items() if np.isfinite(v)}
    h = robot.scaled({f: v for f, v in L.items() if f in robot.fingers}) if L else robot
    if reference is None:
        return h, FrameMap(np.eye(3), np.zeros(3), 0.0)
    ref = reference.scaled({f: v for f, v in L.items() if f in reference.fingers}) if L else reference
    R, t, rms = open_hand_alignment(ref, h, fingers)
    same = reference.name == robot.name and not reference.meta.get("scale_factors") and not robot.meta.get("scale_factors")
    return h, FrameMap(R, t, rms, finger_alignment(ref, h, fingers) if per_finger and not same else {})


def retarget_frame(robot: HandModel, df, fingers: Sequence[str], targets: np.ndarray, *,
                   lengths: Mapping[str, Mapping[str, float]] | None = None, method: str = "dls", tol: float = 1e-3,
                   reference: HandModel | None = None, per_finger: bool = False,
                   progress: Callable[[int], None] | None = None, **kw):
    """Retarget rows of ``df`` (sorted by trial, frame) with fingertip ``targets`` (N, F, 3) onto ``robot``,
    per subject on the robot scaled to that subject's finger ``lengths`` (SPEC §5).  With a ``reference`` model
    (the hand whose frame the targets are in, e.g. human24) targets are first moved into the robot frame by the
    open-hand alignment — of the whole hand, or of each finger with ``per_finger`` (``finger_alignment``).
    Returns the output table (retarget schema columns + one column per robot joint)."""
    import pandas as pd

    N = len(df)
    targets = np.array(targets, float)
    self_align = {}
    q = np.zeros((N, robot.n_joints))
    ferr = np.full((N, len(fingers)), np.nan)
    iters = np.zeros(N, dtype=np.int64)
    man = {f: (np.full(N, np.nan), np.full(N, np.nan)) for f in fingers}
    subj = df["subject"].astype(str).to_numpy()
    seq = sequence_keys(df)
    for s in pd.unique(subj):
        rows = np.flatnonzero(subj == s)
        h, fmap = subject_robot(robot, reference, (lengths or {}).get(s), fingers, per_finger)
        targets[rows] = fmap.apply(targets[rows], fingers)
        self_align[str(s)] = fmap.rms
        T = targets[rows]
        ok = np.isfinite(T).all(axis=2).any(axis=1)  # rows without any target are left NaN; missing fingers are skipped
        sub = rows[ok]
        if sub.size:
            r = solve_sequence(h, targets[sub], fingers, None if seq is None else seq[sub], method=method, tol=tol,
                               progress=progress, **kw)
            q[sub], ferr[sub], iters[sub] = r.q, r.finger_err, r.iterations
            for f, (s1, s2) in finger_manipulability(h, r.q, fingers).items():
                man[f][0][sub], man[f][1][sub] = s1, s2
        if (~ok).any():
            q[rows[~ok]] = np.nan
            if progress:
                progress(int((~ok).sum()))
    out = build_output(df, robot, q, fingers, targets, ferr, iters, man, tol)
    out.attrs["alignment_rms_m"] = self_align
    return out


def build_output(df, robot: HandModel, q: np.ndarray, fingers: Sequence[str], targets: np.ndarray | None,
                 ferr: np.ndarray, iters: np.ndarray, man: Mapping[str, tuple[np.ndarray, np.ndarray]], tol: float):
    import pandas as pd

    N = len(df)
    out: dict[str, object] = {}
    for c in ID_COLUMNS:
        if c in df.columns:
            out[c] = df[c].to_numpy()
        else:
            out[c] = np.full(N, None, dtype=object) if c not in ("frame",) else np.full(N, np.nan)
    res = np.full(N, np.nan)
    valid = np.isfinite(ferr).any(axis=1) if ferr.size else np.zeros(N, bool)
    if valid.any():
        res[valid] = np.nanmax(ferr[valid], axis=1)
    out["residual_m"] = res
    out["reached"] = np.nan_to_num(res, nan=np.inf) < tol
    out["iterations"] = iters.astype(np.int64)
    for f in HUMAN_FINGERS_ORDER:
        i = list(fingers).index(f) if f in fingers else None
        out[f"{f}_err_m"] = ferr[:, i] if i is not None else np.full(N, np.nan)
        out[f"{f}_sigma1"] = man[f][0] if f in man else np.full(N, np.nan)
        out[f"{f}_sigma2"] = man[f][1] if f in man else np.full(N, np.nan)
        for a, k in zip("xyz", range(3)):
            out[f"{f}_target_{a}"] = targets[:, i, k] if (i is not None and targets is not None) else np.full(N, np.nan)
    for j, n in enumerate(robot.joint_names):
        out[n] = q[:, j]
    return pd.DataFrame(out)


HUMAN_FINGERS_ORDER = ("thumb", "index", "middle", "ring", "little")


def open_hand_alignment(reference: HandModel, robot: HandModel, fingers: Sequence[str]) -> tuple[np.ndarray, np.ndarray, float]:
    """Transform from the reference hand frame (the frame the fingertips are in, e.g. human24) to the robot hand
    frame: the reference open hand (all joints zero) is matched to the robot at zero (SPEC §5 open-hand
    calibration).  Fingertips of the shared fingers; finger bases too when fewer than three fingers are shared."""
    fs = [f for f in fingers if f in reference.fingers and f in robot.fingers]
    if reference.name == robot.name and not reference.meta.get("scale_factors") and not robot.meta.get("scale_factors"):
        return np.eye(3), np.zeros(3), 0.0
    tr = reference.fingertips(np.zeros((1, reference.n_joints)))[0]
    tb = robot.fingertips(np.zeros((1, robot.n_joints)))[0]
    src = [tr[reference.fingers.index(f)] for f in fs]
    dst = [tb[robot.fingers.index(f)] for f in fs]
    if len(fs) < 3:
        br, bb = reference.finger_bases(), robot.finger_bases()
        src += [br[f] for f in fs]
        dst += [bb[f] for f in fs]
    if len(src) < 3:
        return np.eye(3), np.zeros(3), float("nan")
    R, t, rms = kabsch(np.array(src), np.array(dst))
    return R, t, float(rms)
