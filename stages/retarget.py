"""Retargeting at table level: human fingertips / keypoints → robot joint tables (Ficuciello et al.).

The solver itself is ``stages/ik.py``; this module turns tables into targets (frames, per-subject scaling,
open-hand alignment), runs the solver and builds the retarget table with its fidelity columns.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np

from handpipe.schemas import arrays

from .handmodel import HandModel, manipulability
from .ik import (  # noqa: F401  (public solver API)
    CHUNK,
    COARSE_STRIDE,
    SMOOTHED_CHUNK,
    SMOOTHED_STRIDE,
    IKResult,
    _max_err,
    continuation_anchors,
    sequence_positions,
    solve_ik,
    solve_sequence,
)
from .rigid import kabsch


def finger_manipulability(hand: HandModel, q: np.ndarray, fingers: Sequence[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """finger → (σ1, σ2) of its translational Jacobian w.r.t. the independent joints that move it (the DexCo paper).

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


# --------------------------------------------------------------------------- table level
# A table here is a pandas DataFrame (glove input, the public retarget_frame) or a pyarrow Table (the pieces of a
# fingertips or keypoints input, read, checked and written without DataFrame conversions; their columns go to and
# from numpy through handpipe.schemas.arrays, so the command never imports pandas: pyarrow's own conversions would)
ID_COLUMNS = ("subject", "sample", "session", "trial", "frame", "grasp", "object")


def column_names(t) -> list[str]:
    """The columns of a DataFrame or a pyarrow Table (or a list of names)."""
    if isinstance(t, (list, tuple)):
        return list(t)
    names = getattr(t, "column_names", None)
    return list(names) if names is not None else list(t.columns)


def column(t, c: str, dtype=None) -> np.ndarray:
    """Column ``c`` of a DataFrame or a pyarrow Table as a numpy array (nulls: NaN in numbers, None in text)."""
    a = arrays.to_numpy(t.column(c)) if hasattr(t, "column_names") else t[c].to_numpy()
    return a if dtype is None else a.astype(dtype)


def tip_columns(df, fingers: Sequence[str] = ("thumb", "index", "middle", "ring", "little")) -> list[str]:
    """Fingers with all three ``{finger}_tip_x/_y/_z`` columns in ``df`` (a table or its column names)."""
    names = set(column_names(df))
    return [f for f in fingers if all(f"{f}_tip_{a}" in names for a in "xyz")]


def tips_array(df, fingers: Sequence[str]) -> np.ndarray:
    return np.stack([np.stack([column(df, f"{f}_tip_{a}", float) for a in "xyz"], axis=1) for f in fingers], axis=1)


def fingertips_from_joints(hand: HandModel, q: np.ndarray, subjects: np.ndarray,
                           lengths: Mapping[str, Mapping[str, float]] | None) -> np.ndarray:
    """FK of the (per-subject scaled) model: glove joint angles → fingertips (N, F, 3) in the hand frame."""
    out = np.empty((len(q), len(hand.fingers), 3))
    for s in arrays.distinct(subjects):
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


def _codes(t, c: str) -> np.ndarray:
    """An integer code per row of column ``c``, equal for equal values (missing values: one code of their own)."""
    if hasattr(t, "column_names"):
        idx = arrays.to_numpy(arrays.compute("dictionary_encode", t.column(c)).combine_chunks().indices)
        return np.nan_to_num(idx, nan=-1).astype(np.int64)
    import pandas as pd

    return pd.factorize(t[c], use_na_sentinel=True)[0]


def sequence_keys(df) -> np.ndarray | None:
    """Trial label per row for warm starts (rows must be sorted by it then frame); None without a frame column."""
    names = column_names(df)
    if "frame" not in names:
        return None
    keys = [c for c in ("subject", "session", "trial") if c in names]
    if not keys:
        return np.zeros(len(df))
    # one integer label per trial: the rows' codes of the id columns, numbered (vectorised; joining strings row by
    # row took seconds)
    codes = np.stack([_codes(df, c) for c in keys], axis=1)
    return np.unique(codes, axis=0, return_inverse=True)[1].reshape(-1)


@dataclass
class FrameMap:
    """Reference-hand frame → robot-hand frame for fingertip targets: one rigid transform for the hand
    (Ficuciello et al.'s open-hand match) and, with per-finger alignment, a similarity per finger instead."""

    R: np.ndarray                     # (3, 3) whole-hand rotation
    t: np.ndarray                     # (3,)
    rms: float                        # open-hand match residual of the whole-hand transform (m)
    fingers: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)  # f → (M, b_ref, b_rob)
    mirrored: bool = False            # a left robot hand: R (and every M) include the mirror x → −x (det −1)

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


def finger_alignment(reference: HandModel, robot: HandModel, fingers: Sequence[str], mirror: bool = False) -> dict[str, tuple]:
    """Per finger, the similarity p_robot = M·(p_ref − b_ref) + b_rob that puts the reference finger's
    base on the robot finger's, its open line on the robot's open line (lengths scaled) and its curl
    on the robot's curl: M = s·F_rob·F_refᵀ.  The open hands then coincide finger by finger, where
    one rigid transform for the hand leaves every difference in finger-base layout as target error.
    ``mirror`` (a left robot hand, ``chirality``): the reference finger's side axis goes onto the robot's
    opposite side, M = s·F_rob·diag(1, 1, −1)·F_refᵀ (det −1: the mirrored finger's frame)."""
    out = {}
    for f in fingers:
        if f not in reference.fingers or f not in robot.fingers:
            continue
        a, b = finger_frame(reference, f), finger_frame(robot, f)
        if a is None or b is None:
            continue
        (b_ref, F_ref, l_ref), (b_rob, F_rob, l_rob) = a, b
        if mirror:
            F_ref = F_ref * np.array([1.0, 1.0, -1.0])   # columns x, y, −z: the mirror image's right-handed frame
        out[f] = ((l_rob / l_ref) * F_rob @ F_ref.T, b_ref, b_rob)
    return out


# x → −x in the human hand frame (docs/keypoints.md, "Hand frame"): a right hand's mirror image is a left hand
MIRROR = np.diag([-1.0, 1.0, 1.0])
# a robot hand is taken for a left hand when the mirrored reference's directions fit it with an rms below this
# fraction of the unmirrored fit's.  Measured against human24 (docs/retarget.md, Frames): the six dex-urdf left
# hands 0.45-0.73, their right twins and every shipped model 1.00-1.79
MIRROR_RATIO = 0.85


@dataclass(frozen=True)
class Chirality:
    """Whether the robot is the mirror image of the reference hand (a left robot hand for right-hand data), from
    the rms of the best proper (det +1) and improper (det −1) rotation between their finger directions."""
    mirrored: bool
    rms_proper: float     # rms of unit vectors (chord length, 0..2)
    rms_mirrored: float

    def note(self, robot: str) -> str:
        deg = [np.degrees(2 * np.arcsin(min(r / 2, 1.0))) for r in (self.rms_proper, self.rms_mirrored)]
        return (f"{robot}: a left hand (the mirrored open hand's finger directions fit {deg[0]:.0f}° -> {deg[1]:.0f}° "
                f"rms): human targets mirrored (x -> -x in the hand frame)")


def hand_directions(hand: HandModel, fingers: Sequence[str]) -> np.ndarray:
    """Unit vectors (K, 3) that fix a hand's handedness: per finger its open line and curl (``finger_frame``),
    and the direction between each pair of finger bases (NaN rows where a finger has none)."""
    out = []
    for f in fingers:
        fr = finger_frame(hand, f)
        out += [fr[1][:, 0], fr[1][:, 1]] if fr is not None else [np.full(3, np.nan)] * 2
    B = hand.finger_bases()
    for i, a in enumerate(fingers):
        for b in fingers[i + 1:]:
            d = B[b] - B[a]
            n = float(np.linalg.norm(d))
            out.append(d / n if n > 1e-9 else np.full(3, np.nan))   # bases in one place (DEXMART's) give no direction
    return np.array(out).reshape(-1, 3)


def chirality(reference: HandModel, robot: HandModel, fingers: Sequence[str]) -> Chirality:
    """Is ``robot`` the mirror image of ``reference``?  Positions cannot tell: the open hand at zero is flat for
    human24 (every fingertip and base at z = 0), and a flat hand and its mirror image fit any robot alike (the
    mirror is then a half turn).  The curl of the fingers (towards the palm) and the order of the finger bases can:
    the best rotation of the reference's finger directions onto the robot's, with and without the mirror
    (unit vectors: scale-free, so hands of another size compare too).  Mirrored when that fit's rms is below
    ``MIRROR_RATIO`` of the unmirrored one's; the same model, or fewer than two shared fingers, never."""
    fs = [f for f in HUMAN_FINGERS_ORDER if f in fingers and f in reference.fingers and f in robot.fingers]
    if len(fs) < 2 or (reference.name == robot.name and not reference.meta.get("scale_factors")
                       and not robot.meta.get("scale_factors")):
        return Chirality(False, 0.0, float("nan"))
    P, Q = hand_directions(reference, fs), hand_directions(robot, fs)
    ok = np.isfinite(P).all(axis=1) & np.isfinite(Q).all(axis=1)
    if ok.sum() < 3:
        return Chirality(False, float("nan"), float("nan"))
    # directions have no origin: each set with its negatives is centred, so the fit is a pure rotation
    P, Q = np.vstack([P[ok], -P[ok]]), np.vstack([Q[ok], -Q[ok]])
    rp = float(kabsch(P, Q)[2])
    rm = float(kabsch(P @ MIRROR, Q)[2])
    return Chirality(bool(rm < MIRROR_RATIO * rp), rp, rm)


def subject_robot(robot: HandModel, reference: HandModel | None, L: Mapping[str, float] | None,
                  fingers: Sequence[str], per_finger: bool = False) -> tuple[HandModel, FrameMap]:
    """The robot scaled to a subject's finger lengths and the map reference frame → robot frame."""
    L = {f: v for f, v in (L or {}).items() if np.isfinite(v)}
    h = robot.scaled({f: v for f, v in L.items() if f in robot.fingers}) if L else robot
    if reference is None:
        return h, FrameMap(np.eye(3), np.zeros(3), 0.0)
    ref = reference.scaled({f: v for f, v in L.items() if f in reference.fingers}) if L else reference
    # handedness is the hand's, not the subject's: decided on the unscaled models, the same for every subject
    mirror = chirality(reference, robot, fingers).mirrored
    R, t, rms = open_hand_alignment(ref, h, fingers, mirror)
    same = reference.name == robot.name and not reference.meta.get("scale_factors") and not robot.meta.get("scale_factors")
    return h, FrameMap(R, t, rms, finger_alignment(ref, h, fingers, mirror) if per_finger and not same else {}, mirror)


@dataclass
class Objective:
    """One objective's tasks for a block of frames: robot vectors, their targets (robot frame) and weights."""
    name: str
    tasks: list
    targets: np.ndarray      # (N, K, 3) m
    weights: np.ndarray      # (N, K)
    huber_delta: float
    scaling: float
    notes: list = field(default_factory=list)
    proj_last: np.ndarray | None = None   # DexPilot: the projection state of the last frame (a continued piece's start)


def _hysteresis(d: np.ndarray, on: float, off: float, pos: np.ndarray, state0: np.ndarray | None = None) -> np.ndarray:
    """Per column of d (N, P): True from a frame with d < on until a frame with d > off (a Schmitt trigger),
    restarting False at the first frame of each trial (pos == 0).  ``state0`` (P,) bool: the state before row 0
    (a trial continued from a piece before: its last frame's)."""
    code = np.where(d < on, 1, np.where(d > off, 0, -1))
    code[(pos == 0)[:, None] & (code < 0)] = 0
    if state0 is not None and len(code):
        code[0] = np.where(code[0] < 0, np.asarray(state0, bool).astype(code.dtype), code[0])
    idx = np.where(code >= 0, np.arange(len(d))[:, None], 0)
    idx = np.maximum.accumulate(idx, axis=0)
    return np.take_along_axis(code, idx, axis=0) == 1


def auto_scaling(robot: HandModel, human: HandModel | None, fingers: Sequence[str]) -> float:
    """Robot / human hand size: ratio of the mean base → tip lengths of the shared fingers (1 without a human model)."""
    if human is None:
        return 1.0
    lr, lh = robot.finger_lengths(), human.finger_lengths()
    fs = [f for f in fingers if f in lr and f in lh and lh[f] > 0]
    return float(np.mean([lr[f] for f in fs]) / np.mean([lh[f] for f in fs])) if fs else 1.0


def build_objective(name: str, cfg: Mapping, robot: HandModel, human_pts: Mapping[str, np.ndarray], R: np.ndarray,
                    position_targets: np.ndarray, fingers: Sequence[str], pos: np.ndarray,
                    human_model: HandModel | None = None, proj0: np.ndarray | None = None) -> Objective:
    """Tasks and targets of objective ``name`` for N frames.  ``human_pts``: human point name → (N, 3) in the
    human hand frame (wrist at the origin); ``R`` rotates the human hand frame onto the robot's; position targets
    (N, F, 3) are the fingertips already moved into the robot frame; ``pos``: frame position within its trial."""
    from .ik import Point, VectorTask
    from .retarget_config import vector_tasks

    N = len(position_targets)
    if name == "position":
        tasks = [VectorTask(Point("palm"), Point("tip", f)) for f in fingers]
        return Objective(name, tasks, position_targets, np.ones((N, len(tasks))), np.inf, 1.0)
    oc = cfg[name]
    s = oc["scaling"]
    s = auto_scaling(robot, human_model, fingers) if s == "auto" else float(s)
    nan = np.full((N, 3), np.nan)

    def hv(a, b):
        return (human_pts.get(b, nan) - human_pts.get(a, nan)) @ R.T
    notes = []
    if name == "vector":
        tasks, pairs, w = vector_tasks(cfg, robot)
        keep = [k for k, (a, b) in enumerate(pairs) if a in human_pts and b in human_pts]
        missing = sorted({p for k, ab in enumerate(pairs) if k not in keep for p in ab if p not in human_pts})
        if missing:
            notes.append(f"vector objective: {len(pairs) - len(keep)} vector(s) left out, the input has no "
                         f"{', '.join(missing)} (a 21-keypoint table has them)")
        tasks = [tasks[k] for k in keep]
        T = np.stack([s * hv(*pairs[k]) for k in keep], axis=1) if keep else np.zeros((N, 0, 3))
        W = np.broadcast_to(np.array([w[k] for k in keep]), (N, len(keep))).copy()
        return Objective(name, tasks, T, W, float(oc["huber_delta"]), s, notes)
    # DexPilot: vectors between fingertips (thumb–finger pairs first) and wrist → fingertip
    fs = [f for f in oc["fingers"] if f in fingers and f"{f}_tip" in human_pts]
    if len(fs) < 2:
        raise ValueError(f"dexpilot objective: expected at least two fingers with targets among {oc['fingers']}, found {fs}")
    m = len(fs)
    pairs = [(j, i) for i in range(m - 1) for j in range(i + 1, m)]  # (origin, task) finger indices
    primary = np.array([i == 0 for _, i in pairs])
    tasks = [VectorTask(Point("tip", fs[j]), Point("tip", fs[i])) for j, i in pairs]
    tasks += [VectorTask(Point("palm"), Point("tip", f)) for f in fs]
    H = np.stack([hv(f"{fs[j]}_tip", f"{fs[i]}_tip") for j, i in pairs] + [hv("wrist", f"{f}_tip") for f in fs], axis=1)
    P = len(pairs)
    d = np.linalg.norm(H[:, :P], axis=2)
    dn = np.nan_to_num(d, nan=np.inf)
    proj = np.zeros((N, P), bool)
    proj[:, primary] = _hysteresis(dn[:, primary], oc["project_dist"], oc["escape_dist"], pos, proj0)
    # a finger–finger pair closes only when both its fingers pinch the thumb (DexPilot's secondary projection)
    thumb_pair = {j: k for k, (j, i) in enumerate(pairs) if i == 0}
    for k, (j, i) in enumerate(pairs):
        if i > 0:
            proj[:, k] = proj[:, thumb_pair[i]] & proj[:, thumb_pair[j]] & (dn[:, k] <= oc["project_dist"])
    eta = np.where(primary, oc["eta1"], oc["eta2"])
    unit = H[:, :P] / (d[:, :, None] + 1e-6)
    T = s * H
    T[:, :P] = np.where(proj[:, :, None], unit * eta[None, :, None], T[:, :P])
    high = np.where(primary, oc["pinch_weight"], oc["pair_weight"])
    W = np.empty((N, P + m))
    W[:, :P] = np.where(proj, high[None], 1.0)
    W[:, P:] = (P + m) if oc["wrist_weight"] == "auto" else float(oc["wrist_weight"])
    return Objective(name, tasks, T, W, float(oc["huber_delta"]), s, notes, proj[-1, primary].copy() if N else proj0)


def lowpass(q: np.ndarray, pos: np.ndarray, alpha: float, y0: np.ndarray | None = None) -> np.ndarray:
    """Exponential low-pass along each trial: y_t = α·q_t + (1 − α)·y_{t−1}, y = q at a trial's first frame.
    ``y0``: the filter output before row 0 (a trial continued from a piece before: its last frame's)."""
    from scipy.signal import lfilter

    if alpha >= 1.0 or not len(q):
        return q
    out = np.empty_like(q)
    starts = sorted(set(np.flatnonzero(pos == 0).tolist()) | ({0} if y0 is not None else set())) + [len(q)]
    for a, b in zip(starts[:-1], starts[1:]):  # one filter call per trial (vectorised over frames and joints)
        zi = (1 - alpha) * (y0 if (a == 0 and y0 is not None) else q[a])
        out[a:b] = lfilter([alpha], [1.0, -(1.0 - alpha)], q[a:b], axis=0, zi=zi[None, :])[0]
    return out


def fidelity(robot: HandModel, q: np.ndarray, human_pts: Mapping[str, np.ndarray], R: np.ndarray,
             fingers: Sequence[str]) -> dict[str, np.ndarray]:
    """How well the robot copies the human, per frame: thumb–finger distances of human (its own hand) and robot
    (m), and the cosine between the human wrist → tip direction (rotated into the robot frame) and the robot's
    palm → tip direction, per finger."""
    N = len(q)
    tips = robot.fingertips(np.nan_to_num(q))
    tips[~np.isfinite(q).all(axis=1)] = np.nan
    rob = {f: tips[:, robot.fingers.index(f)] for f in fingers}
    out = {}
    nan = np.full(N, np.nan)
    for f in HUMAN_FINGERS_ORDER[1:]:
        ok = f in rob and "thumb" in rob and f"{f}_tip" in human_pts and "thumb_tip" in human_pts
        out[f"pinch_{f}_human_m"] = np.linalg.norm(human_pts[f"{f}_tip"] - human_pts["thumb_tip"], axis=1) if ok else nan
        out[f"pinch_{f}_robot_m"] = np.linalg.norm(rob[f] - rob["thumb"], axis=1) if ok else nan
    for f in HUMAN_FINGERS_ORDER:
        if f in rob and f"{f}_tip" in human_pts:
            hvec = (human_pts[f"{f}_tip"] - human_pts.get("wrist", np.zeros((N, 3)))) @ R.T
            num = np.einsum("ij,ij->i", hvec, rob[f])
            den = np.linalg.norm(hvec, axis=1) * np.linalg.norm(rob[f], axis=1)
            out[f"{f}_cos"] = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
        else:
            out[f"{f}_cos"] = nan
    return out


INIT_ITER = 15  # iterations of the position solve that starts the vector / DexPilot solves
INIT_STALL = 1e-2  # ... which stops a frame whose accepted step improved its squared error by less than this fraction


def retarget_frame(robot: HandModel, df, fingers: Sequence[str], targets: np.ndarray, *,
                   lengths: Mapping[str, Mapping[str, float]] | None = None, method: str = "dls", tol: float = 1e-3,
                   reference: HandModel | None = None, per_finger: bool = False,
                   progress: Callable[[int], None] | None = None, objective: str = "position",
                   config: Mapping | None = None, keypoints: Mapping[str, np.ndarray] | None = None,
                   smooth: bool = True, lowpass_alpha: float = 1.0, carry: Mapping | None = None, **kw):
    """Retarget rows of ``df`` (sorted by trial, frame) with fingertip ``targets`` (N, F, 3) onto ``robot``,
    per subject on the robot scaled to that subject's finger ``lengths`` (Ficuciello et al.).  With a ``reference`` model
    (the hand whose frame the targets are in, e.g. human24) targets are first moved into the robot frame by the
    open-hand alignment — of the whole hand, or of each finger with ``per_finger`` (``finger_alignment``).

    ``objective``: ``position`` (fingertips onto the robot's), ``vector`` or ``dexpilot`` (``config``, see
    ``retarget_config``), all solved by ``ik.solve_tasks`` from the per-frame position solve; in sequences
    (a ``frame`` column) with ``smooth`` the config's step regulariser couples neighbouring frames.
    ``keypoints``: human point name → (N, 3) in the hand frame (a 21-keypoint table), besides the fingertips.
    ``lowpass_alpha`` < 1: exponential filter of the joint trajectories.  Returns the output table (retarget
    schema columns + one column per robot joint).

    In pieces: ``df`` holds one trial's next consecutive frames and ``carry`` is ``out.attrs["carry"]`` of the
    piece before (None: the trial's first piece); warm starts, the step regulariser, DexPilot's projection state
    and the low-pass continue from it, so the pieces give the whole trial's solution (``docs/retarget.md``)."""
    import pandas as pd

    cols, info = retarget_columns(robot, df, fingers, targets, lengths=lengths, method=method, tol=tol,
                                  reference=reference, per_finger=per_finger, progress=progress, objective=objective,
                                  config=config, keypoints=keypoints, smooth=smooth, lowpass_alpha=lowpass_alpha,
                                  carry=carry, **kw)
    out = pd.DataFrame(cols)
    out.attrs.update(info)
    return out


def retarget_columns(robot: HandModel, df, fingers: Sequence[str], targets: np.ndarray, **kw) -> tuple[dict, dict]:
    """``retarget_frame``'s computation for a DataFrame or a pyarrow Table ``df``: the output columns (name →
    array) and the info (``carry``, ``alignment_rms_m``, ``notes``, ``scaling``) that retarget_frame puts in its
    table's attrs.  The keywords are retarget_frame's, every one given."""
    from threadpoolctl import threadpool_limits

    from .ik import lapack

    lapack()   # scipy's LAPACK and its own OpenBLAS: loaded before the limit below, which covers only loaded libraries

    # the solves are many tiny batched products: BLAS threads only contend (OpenBLAS's, on a loaded 2-core host,
    # made the Shadow DexPilot solve 40x slower in CPU time: 120 s vs 3 s for 3,000 frames).  threadpoolctl limits
    # the libraries loaded when the block starts, so scipy's LAPACK (the banded solve's) is loaded first:
    # a URDF hand read from the model cache no longer imports scipy on the way (trimesh did), and its banded
    # solves ran on unlimited threads (0.2 s instead of 2 ms each at load 3)
    with threadpool_limits(limits=1, user_api="blas"):
        return _retarget_frame(robot, df, fingers, targets, **kw)


def _retarget_frame(robot, df, fingers, targets, *, lengths, method, tol, reference, per_finger, progress, objective,
                    config, keypoints, smooth, lowpass_alpha, carry=None, **kw):
    from .ik import polish_tips, solve_tasks
    from .retarget_config import default_config, smoothing_for

    cfg = dict(config) if config is not None else default_config(robot)
    sm = smoothing_for(cfg, objective)
    N = len(df)
    human_tips = np.array(targets, float)
    targets = human_tips.copy()
    self_align = {}
    q = np.zeros((N, robot.n_joints))
    ferr = np.full((N, len(fingers)), np.nan)
    iters = np.zeros(N, dtype=np.int64)
    man = {f: (np.full(N, np.nan), np.full(N, np.nan)) for f in fingers}
    fid: dict[str, np.ndarray] = {}
    obj_err = np.full(N, np.nan)
    notes: list[str] = []
    scalings = {}
    subj = column(df, "subject").astype(str)
    seq = sequence_keys(df)
    carry_out: dict = {}
    if seq is not None and len(arrays.distinct(seq)) > 1 and carry:
        raise ValueError("retarget_frame: a continued piece (carry) must hold one trial")
    for s in subj[np.sort(np.unique(subj, return_index=True)[1])]:   # in order of appearance
        rows = np.flatnonzero(subj == s)
        if lengths and not (lengths.get(s) or {}):
            n = f"subject {s}: no finger lengths (subjects table or open-hand frames): robot not scaled for it"
            if n not in notes:
                notes.append(n)
        h, fmap = subject_robot(robot, reference, (lengths or {}).get(s), fingers, per_finger)
        targets[rows] = fmap.apply(targets[rows], fingers)
        self_align[str(s)] = fmap.rms
        T = targets[rows]
        ok = np.isfinite(T).all(axis=2).any(axis=1)  # rows without any target are left NaN; missing fingers are skipped
        sub = rows[ok]
        if sub.size:
            sq = None if seq is None else seq[sub]
            pts = {"wrist": np.zeros((sub.size, 3))}
            pts.update({f"{f}_tip": human_tips[sub, j] for j, f in enumerate(fingers)})
            if keypoints:
                pts.update({k: np.asarray(v, float)[sub] for k, v in keypoints.items()})
            c_in = carry if (carry and sq is not None) else {}
            pos0 = int(c_in.get("pos0", 0))
            pos = np.zeros(sub.size, np.int64) if sq is None else sequence_positions(sq) + pos0
            lam = float(sm["step_weight"]) if (smooth and sq is not None) else 0.0
            ref_s = None
            if reference is not None:
                L = {f: v for f, v in ((lengths or {}).get(s) or {}).items() if np.isfinite(v) and f in reference.fingers}
                ref_s = reference.scaled(L) if L else reference
            ob = None
            init = targets[sub]
            if objective != "position" or lam > 0:
                ob = build_objective(objective, cfg, h, pts, fmap.R, targets[sub], fingers, pos, ref_s, c_in.get("proj"))
                notes += [n for n in ob.notes if n not in notes]
                scalings[str(s)] = ob.scaling
                if objective != "position":
                    # start from the fingertips the objective's palm → tip vectors ask for (its scaled targets)
                    init = init.copy()
                    for k, t in enumerate(ob.tasks):
                        if t.origin.kind == "palm" and t.task.kind == "tip" and t.task.finger in fingers:
                            init[:, list(fingers).index(t.task.finger)] = np.where(
                                ob.weights[:, k:k + 1] > 0, ob.targets[:, k], np.nan)
                    # only a start for the objective's own solve: a short position solve, no hunt for unreachable tips
                    # (15 iterations, not 30: −15 % time at equal error and jumps on the Allegro/Shadow benchmark;
                    # 3 or 8 leave Shadow's vector start off its branch: more jumps)
                    # and a frame stops once an accepted step improves its squared error by less than 1 % (an
                    # unreachable, scaled target plateaus after a few steps: −30 % time of the vector solve on the
                    # benchmark, errors and jumps within ±0.01 mm / ±10 of the 15 full iterations)
                    kw = {**kw, "restarts": 0, "max_iter": min(kw.get("max_iter") or INIT_ITER, INIT_ITER),
                          "stall_tol": INIT_STALL}
            # the warm-start levels: shorter chunks when the coupled solve below joins the postures up (SMOOTHED_CHUNK)
            chunk, stride = (SMOOTHED_CHUNK, SMOOTHED_STRIDE) if lam > 0 else (CHUNK, COARSE_STRIDE)
            if objective == "position":
                r = solve_sequence(h, init, fingers, sq, method=method, tol=tol, progress=progress, pos0=pos0,
                                   history=c_in.get("history"), chunk=chunk, coarse_stride=stride, **kw)
            else:
                # every frame at once from its nearest workspace sample: the coupled solve below joins them up
                r = solve_ik(h, init, fingers, None, method=method, tol=tol, **kw)
                if progress:
                    progress(sub.size)
            qs = r.q
            q_coupled = None
            if ob is not None:
                rt_ = solve_tasks(h, ob.tasks, ob.targets, ob.weights, qs, sq, huber_delta=ob.huber_delta,
                                  step_weight=lam, chunk=int(sm["chunk"]), max_iter=int(sm["max_iter"]),
                                  pos0=pos0, q_before=c_in.get("q_coupled"))
                qs = rt_.q
                q_coupled = qs[-1].copy()
                iters[sub] = r.iterations + rt_.iterations
                if objective == "position":
                    # polish each frame back onto its targets by minimum-norm steps: exact again, and on a redundant
                    # finger the steps leave the smooth null-space choice where the coupled solve put it (the tip
                    # solver's own DLS steps: 0.11 instead of 0.25 s on 10,000 Allegro frames, and every tip within
                    # 1e-9 m where the task solver's 10 iterations left up to 0.27 mm)
                    rp = polish_tips(h, ob.targets, fingers, qs)
                    qs = rp.q
                    iters[sub] += rp.iterations
            else:
                ob = None
                iters[sub] = r.iterations
            y_last = None
            if lowpass_alpha < 1.0 and sq is not None:
                y = lowpass(qs, pos, lowpass_alpha, c_in.get("y"))
                y_last = y[-1].copy()
                qs = np.clip(y, h.lower, h.upper)
            if sq is not None:
                # what the trial's next piece starts from: the anchors of the warm starts, the coupled solve's last
                # pose, the low-pass output and DexPilot's projection state of the last frame
                end = pos0 + sub.size
                hist = dict(c_in.get("history") or {})
                if objective == "position":
                    hist.update({int(p): (r.q[i].copy(), float(r.residual[i])) for i, p in enumerate(pos.tolist())
                                 if p >= end - stride - 1})
                carry_out = {"pos0": end, "history": {a: hist[a] for a in continuation_anchors(end, chunk, stride)
                                                      if a in hist},
                             "q_coupled": q_coupled if ob is not None else None, "y": y_last,
                             "proj": ob.proj_last if ob is not None else None}
            q[sub] = qs
            tips = h.fingertips(qs)[:, [h.fingers.index(f) for f in fingers]]
            ferr[sub] = np.linalg.norm(tips - targets[sub], axis=2)
            if ob is not None and ob.tasks:
                from .ik import robot_vectors

                e = np.linalg.norm(robot_vectors(h, ob.tasks, qs) - ob.targets, axis=2)
                e[ob.weights <= 0] = np.nan
                obj_err[sub] = _max_err(e)
            else:
                obj_err[sub] = _max_err(ferr[sub])
            for f, (s1, s2) in finger_manipulability(h, qs, fingers).items():
                man[f][0][sub], man[f][1][sub] = s1, s2
            for k, v in fidelity(h, qs, pts, fmap.R, fingers).items():
                fid.setdefault(k, np.full(N, np.nan))[sub] = v
        if (~ok).any():
            q[rows[~ok]] = np.nan
            if progress:
                progress(int((~ok).sum()))
    if seq is not None and carry and not carry_out:   # a piece without a target: the trial continues unchanged
        carry_out = dict(carry)
    out = output_columns(df, robot, q, fingers, targets, ferr, iters, man, tol, fid, obj_err)
    return out, {"carry": carry_out or None, "alignment_rms_m": self_align, "notes": notes, "scaling": scalings}


def output_columns(df, robot: HandModel, q: np.ndarray, fingers: Sequence[str], targets: np.ndarray | None,
                   ferr: np.ndarray, iters: np.ndarray, man: Mapping[str, tuple[np.ndarray, np.ndarray]], tol: float,
                   fid: Mapping[str, np.ndarray] | None = None, obj_err: np.ndarray | None = None) -> dict[str, object]:
    """The retarget table's columns (name → array; the ids as ``df`` has them: a pyarrow Table's as Arrow arrays)."""
    N = len(df)
    out: dict[str, object] = {}
    names = set(column_names(df))
    arrow = hasattr(df, "column_names")
    for c in ID_COLUMNS:
        if c in names:
            out[c] = df.column(c) if arrow else df[c].to_numpy()
        else:
            out[c] = np.full(N, None, dtype=object) if c not in ("frame",) else np.full(N, np.nan)
    res = np.full(N, np.nan)
    valid = np.isfinite(ferr).any(axis=1) if ferr.size else np.zeros(N, bool)
    if valid.any():
        res[valid] = np.nanmax(ferr[valid], axis=1)
    out["residual_m"] = res
    out["reached"] = np.nan_to_num(res, nan=np.inf) < tol
    out["iterations"] = iters.astype(np.int64)
    out["objective_err_m"] = res.copy() if obj_err is None else obj_err
    for f in HUMAN_FINGERS_ORDER:
        i = list(fingers).index(f) if f in fingers else None
        out[f"{f}_err_m"] = ferr[:, i] if i is not None else np.full(N, np.nan)
        out[f"{f}_sigma1"] = man[f][0] if f in man else np.full(N, np.nan)
        out[f"{f}_sigma2"] = man[f][1] if f in man else np.full(N, np.nan)
        for a, k in zip("xyz", range(3)):
            out[f"{f}_target_{a}"] = targets[:, i, k] if (i is not None and targets is not None) else np.full(N, np.nan)
    fid = fid or {}
    for f in HUMAN_FINGERS_ORDER[1:]:
        for who in ("human", "robot"):
            out[f"pinch_{f}_{who}_m"] = fid.get(f"pinch_{f}_{who}_m", np.full(N, np.nan))
    for f in HUMAN_FINGERS_ORDER:
        out[f"{f}_cos"] = fid.get(f"{f}_cos", np.full(N, np.nan))
    for j, n in enumerate(robot.joint_names):
        out[n] = q[:, j]
    return out


def fidelity_summary(table, tol: float) -> dict[str, object]:
    """Medians of the fidelity columns: pinch distance error |robot − human| (mm) per finger, cosine per finger,
    and the fraction of frames with every fingertip within ``tol``."""
    out: dict[str, object] = {}
    res = table["residual_m"].to_numpy(dtype=float)
    ok = np.isfinite(res)
    out["within_tol"] = float((res[ok] < tol).mean()) if ok.any() else None
    pin, cos = {}, {}
    for f in HUMAN_FINGERS_ORDER[1:]:
        d = (table[f"pinch_{f}_robot_m"] - table[f"pinch_{f}_human_m"]).abs().to_numpy(dtype=float)
        if np.isfinite(d).any():
            pin[f] = float(np.nanmedian(d) * 1e3)
    for f in HUMAN_FINGERS_ORDER:
        c = table[f"{f}_cos"].to_numpy(dtype=float)
        if np.isfinite(c).any():
            cos[f] = float(np.nanmedian(c))
    e = table["objective_err_m"].to_numpy(dtype=float)
    out["objective_err_median_mm"] = float(np.nanmedian(e) * 1e3) if np.isfinite(e).any() else None
    out["pinch_err_median_mm"] = pin
    out["cos_median"] = cos
    return out


# --------------------------------------------------------------------------- inputs → targets (the command's computations)
def keypoint_names() -> tuple[str, ...]:
    """The canonical 21 keypoint names (MediaPipe/MANO order, schemas/keypoints/canonical21.json)."""
    from handpipe.schemas import load_keypoint_layout

    return tuple(load_keypoint_layout().names)


def human_points_from_table(df) -> dict[str, np.ndarray]:
    """Every keypoint with all three ``{name}_x/_y/_z`` columns in ``df`` (m, hand frame) → (N, 3)."""
    out = {}
    names = set(column_names(df))
    for k in keypoint_names():
        cols = [f"{k}_{a}" for a in "xyz"]
        if all(c in names for c in cols):
            out[k] = np.stack([column(df, c, float) for c in cols], axis=1)
    return out


def glove_targets(df, human: HandModel, robot: HandModel, lengths: Mapping[str, Mapping[str, float]]):
    """Glove rows → (fingers, fingertip targets (N, F, 3) of the subject-scaled human24, per-subject lengths the
    robot is scaled to, notes)."""
    from handpipe.schemas import HUMAN24_JOINTS

    qh = df[list(HUMAN24_JOINTS)].to_numpy(dtype=float)
    subj = df["subject"].astype(str).to_numpy()
    tips_h = fingertips_from_joints(human, qh, subj, lengths)
    fingers = [f for f in HUMAN_FINGERS_ORDER if f in robot.fingers]
    targets = tips_h[:, [human.fingers.index(f) for f in fingers]]
    # the subject's hand is the scaled human24: scale the robot to those finger lengths
    hl = {s: {**human.finger_lengths(), **lengths.get(s, {})} for s in arrays.distinct(subj)}
    notes = [] if lengths else ["no subjects table: glove fingertips from the unscaled human24 model"]
    return fingers, targets, hl, notes, glove_keypoints(human, qh, subj, lengths)


def glove_keypoints(human: HandModel, q: np.ndarray, subjects: np.ndarray,
                    lengths: Mapping[str, Mapping[str, float]] | None) -> dict[str, np.ndarray]:
    """The 21 keypoints (name → (N, 3), hand frame) of the per-subject scaled human24 at the glove angles."""
    from .keypoints.fk import keypoints21

    out = np.empty((len(q), 21, 3))
    for s in arrays.distinct(subjects):
        rows = np.flatnonzero(subjects == s)
        L = (lengths or {}).get(s)
        h = human.scaled({f: v for f, v in L.items() if f in human.fingers and np.isfinite(v)}) if L else human
        out[rows] = keypoints21(h, q[rows])
    return {n: out[:, k] for k, n in enumerate(keypoint_names())}


def open_hand_lengths(df, robot: HandModel, fingers: Sequence[str]) -> dict[str, dict[str, float]]:
    """Per-subject finger lengths measured from the rows flagged ``open_hand`` (mean fingertips)."""
    out = {}
    if "open_hand" not in df.columns:
        return out
    for s, d in df[df["open_hand"].fillna(False).astype(bool)].groupby("subject"):
        T = np.nanmean(tips_array(d, fingers), axis=0)
        out[str(s)] = lengths_from_open_hand(robot, T, fingers)
    return out


def joint_map_retarget(df, robot: HandModel, mapping: Mapping[str, Mapping], fingers: Sequence[str], targets: np.ndarray,
                       reference: HandModel | None, lengths: Mapping[str, Mapping[str, float]] | None,
                       per_finger: bool, tol: float):
    """``--method joint-map``: robot joints by the linear map of the glove's human24 joints, with the fingertip
    errors against the (aligned) human fingertips, manipulability and fidelity columns as for IK."""
    from handpipe.schemas import HUMAN24_JOINTS

    N = len(df)
    q = joint_map(df[list(HUMAN24_JOINTS)].to_numpy(dtype=float), HUMAN24_JOINTS, mapping, robot)
    ferr = np.full((N, len(fingers)), np.nan)
    man = {f: (np.full(N, np.nan), np.full(N, np.nan)) for f in fingers}
    fid: dict[str, np.ndarray] = {}
    subj = df["subject"].astype(str).to_numpy()
    human_tips = np.array(targets, float)
    targets = human_tips.copy()
    for s in arrays.distinct(subj):
        rows = np.flatnonzero(subj == s)
        h, fmap = subject_robot(robot, reference, (lengths or {}).get(s), fingers, per_finger)
        targets[rows] = fmap.apply(targets[rows], fingers)
        qs = np.nan_to_num(q[rows])
        reached = h.fingertips(qs)[:, [robot.fingers.index(f) for f in fingers]]
        ferr[rows] = np.linalg.norm(reached - targets[rows], axis=2)
        for f, (s1, s2) in finger_manipulability(h, qs, fingers).items():
            man[f][0][rows], man[f][1][rows] = s1, s2
        pts = {"wrist": np.zeros((rows.size, 3)), **{f"{f}_tip": human_tips[rows, j] for j, f in enumerate(fingers)}}
        for k, v in fidelity(h, qs, pts, fmap.R, fingers).items():
            fid.setdefault(k, np.full(N, np.nan))[rows] = v
    return output_columns(df, robot, q, fingers, targets, ferr, np.zeros(N, np.int64), man, tol, fid)


def retarget_summary(table, fingers: Sequence[str], tol: float, solve_s: float, notes: Sequence[str]) -> dict:
    """The numbers the command prints and the run manifest keeps."""
    N = len(table)
    res = table["residual_m"].to_numpy(dtype=float)
    ok = np.isfinite(res)
    return {"frames": int(N), "frames_without_tips": int(N - ok.sum()), "fingers": list(fingers),
            "reached": int(table["reached"].sum()),
            "solve_s": round(solve_s, 4), "frames_per_s": round(N / solve_s, 1) if solve_s > 0 else None,
            "median_residual_mm": float(np.median(res[ok]) * 1e3) if ok.any() else None,
            "p95_residual_mm": float(np.percentile(res[ok], 95) * 1e3) if ok.any() else None,
            "fidelity": fidelity_summary(table, tol), "notes": list(notes)}


HUMAN_FINGERS_ORDER = ("thumb", "index", "middle", "ring", "little")


# --------------------------------------------------------------------------- the summary of a table read in batches
def _sortable(x: np.ndarray) -> np.ndarray:
    """float64 → uint64 keys in the same order (IEEE bits, negative numbers flipped)."""
    b = np.ascontiguousarray(x, dtype=np.float64).view(np.uint64)
    return np.where(b >> np.uint64(63), ~b, b | np.uint64(1 << 63))


def order_statistics(read: Callable[[], Iterable[Mapping[str, np.ndarray]]], wanted: Mapping[str, Sequence[int]],
                     limit: int = 1 << 17) -> dict[str, dict[int, float]]:
    """Exact k-th smallest finite values (0-based ``wanted[column]``) of columns read in batches: ``read()`` yields
    {column: values} batch by batch, again on every call.  Radix selection on the float bits, 16 bits a pass: each
    pass keeps one histogram of 65,536 counts per wanted value, then the values of the bin the k-th falls in once
    at most ``limit`` are left — memory stays bounded however long the table (2 to 4 passes)."""
    state = {(c, k): [np.uint64(0), 0, k] for c, ks in wanted.items() for k in ks}   # prefix, its bits, rank in it
    out: dict[str, dict[int, float]] = {c: {} for c in wanted}
    collect: dict[tuple[str, int], list] = {}
    while any(key[1] not in out[key[0]] for key in state):
        todo = [key for key in state if key[1] not in out[key[0]]]
        hist = {key: np.zeros(1 << 16, np.int64) for key in todo if key not in collect}
        vals: dict[tuple[str, int], list] = {key: [] for key in todo if key in collect}
        for batch in read():
            for c in {key[0] for key in todo}:
                x = np.asarray(batch[c], float)
                u = _sortable(x[np.isfinite(x)])
                for key in todo:
                    if key[0] != c:
                        continue
                    prefix, bits, _ = state[key]
                    sel = u if bits == 0 else u[(u >> np.uint64(64 - bits)) == prefix]
                    if key in vals:
                        vals[key].append(sel)
                    else:
                        hist[key] += np.bincount(((sel >> np.uint64(48 - bits)) & np.uint64(0xFFFF)).astype(np.int64),
                                                 minlength=1 << 16)
        for key in todo:
            prefix, bits, rank = state[key]
            if key in vals:
                v = np.concatenate(vals[key]) if vals[key] else np.zeros(0, np.uint64)
                kth = np.partition(v, rank)[rank]
                b = np.where(kth >> np.uint64(63), kth & ~np.uint64(1 << 63), ~kth)
                out[key[0]][key[1]] = float(np.array([b], np.uint64).view(np.float64)[0])
                continue
            cum = np.cumsum(hist[key])
            binv = int(np.searchsorted(cum, rank, side="right"))
            below = int(cum[binv - 1]) if binv else 0
            state[key] = [(prefix << np.uint64(16)) | np.uint64(binv) if bits else np.uint64(binv), bits + 16, rank - below]
            if int(hist[key][binv]) <= limit or bits + 16 >= 64:
                collect[key] = True
    return out


def _median_ranks(n: int) -> list[int]:
    return [(n - 1) // 2, n // 2] if n else []


def _median(v: Mapping[int, float], n: int) -> float:
    """``np.median`` from the two middle order statistics (the same arithmetic: their mean)."""
    a, b = v[(n - 1) // 2], v[n // 2]
    return float(np.mean(np.array([a, b]))) if n % 2 == 0 else float(a)


def _percentile_ranks(n: int, q: float) -> tuple[int, int, float]:
    """``np.percentile``'s (linear method) two order statistics and weight."""
    vi = (n - 1) * np.true_divide(q, 100)
    lo = int(np.floor(vi))
    return min(lo, n - 1), min(lo + 1, n - 1), float(vi - np.floor(vi))


def _lerp(a: float, b: float, t: float) -> float:
    """numpy's interpolation of quantiles (``_lerp``): the same rounding."""
    d = b - a
    return float(b - d * (1 - t)) if t >= 0.5 else float(a + d * t)


def retarget_summary_batches(read: Callable[[], Iterable[Mapping[str, np.ndarray]]], fingers: Sequence[str],
                             tol: float, solve_s: float, notes: Sequence[str]) -> dict:
    """``retarget_summary`` of a table read in batches (``read()`` yields {column: values} for the columns of the
    summary, again on every call): the same numbers (exact medians and percentiles by ``order_statistics``),
    memory bounded by a batch."""
    n_rows = reached = n_res = n_within = 0
    counts: dict[str, int] = {}
    med_cols = ["objective_err_m"] + [f"pinch_{f}_err" for f in HUMAN_FINGERS_ORDER[1:]] + [f"{f}_cos" for f in HUMAN_FINGERS_ORDER]

    def derived():
        for b in read():
            d = dict(b)
            for f in HUMAN_FINGERS_ORDER[1:]:
                d[f"pinch_{f}_err"] = np.abs(np.asarray(b[f"pinch_{f}_robot_m"], float) - np.asarray(b[f"pinch_{f}_human_m"], float))
            yield d
    for b in derived():
        res = np.asarray(b["residual_m"], float)
        ok = np.isfinite(res)
        n_rows += len(res)
        reached += int(np.asarray(b["reached"], bool).sum())
        n_res += int(ok.sum())
        n_within += int((res[ok] < tol).sum())
        for c in med_cols:
            counts[c] = counts.get(c, 0) + int(np.isfinite(np.asarray(b[c], float)).sum())
    lo, hi, t = _percentile_ranks(n_res, 95) if n_res else (0, 0, 0.0)
    wanted = {"residual_m": sorted({*_median_ranks(n_res), *((lo, hi) if n_res else ())}),
              **{c: _median_ranks(counts.get(c, 0)) for c in med_cols}}
    stats = order_statistics(derived, {c: ks for c, ks in wanted.items() if ks})
    fid: dict[str, object] = {"within_tol": n_within / n_res if n_res else None}
    e = counts.get("objective_err_m", 0)
    fid["objective_err_median_mm"] = _median(stats["objective_err_m"], e) * 1e3 if e else None
    fid["pinch_err_median_mm"] = {f: _median(stats[f"pinch_{f}_err"], counts[f"pinch_{f}_err"]) * 1e3
                                  for f in HUMAN_FINGERS_ORDER[1:] if counts.get(f"pinch_{f}_err")}
    fid["cos_median"] = {f: _median(stats[f"{f}_cos"], counts[f"{f}_cos"]) for f in HUMAN_FINGERS_ORDER if counts.get(f"{f}_cos")}
    r = stats.get("residual_m", {})
    # frames without any fingertip (a missing detection of every finger) are rows of NaN: not solved, not counted in
    # reached / within_tol, whose denominator is the solved frames (frames - frames_without_tips)
    return {"frames": int(n_rows), "frames_without_tips": int(n_rows - n_res), "fingers": list(fingers),
            "reached": int(reached),
            "solve_s": round(solve_s, 4), "frames_per_s": round(n_rows / solve_s, 1) if solve_s > 0 else None,
            "median_residual_mm": _median(r, n_res) * 1e3 if n_res else None,
            "p95_residual_mm": _lerp(r[lo], r[hi], t) * 1e3 if n_res else None,
            "fidelity": fid, "notes": list(notes)}


SUMMARY_COLUMNS = (["residual_m", "reached", "objective_err_m"]
                   + [f"pinch_{f}_{w}_m" for f in HUMAN_FINGERS_ORDER[1:] for w in ("robot", "human")]
                   + [f"{f}_cos" for f in HUMAN_FINGERS_ORDER])


def open_hand_alignment(reference: HandModel, robot: HandModel, fingers: Sequence[str],
                        mirror: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Transform from the reference hand frame (the frame the fingertips are in, e.g. human24) to the robot hand
    frame: the reference open hand (all joints zero) is matched to the robot at zero (Ficuciello et al.'s open-hand
    calibration).  Fingertips of the shared fingers; finger bases too when fewer than three fingers are shared.
    ``mirror`` (a left robot hand, ``chirality``): the reference points are mirrored first, R = R_fit·MIRROR
    (det −1), so p_robot = R·p + t maps right-hand data onto the left hand."""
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
    if mirror:
        R, t, rms = kabsch(np.array(src) @ MIRROR, np.array(dst))
        return R @ MIRROR, t, float(rms)
    R, t, rms = kabsch(np.array(src), np.array(dst))
    return R, t, float(rms)
