"""Comparing synergy spaces: principal angles between the first K synergies of two fits.

Two fits over the same joints (two subject groups, two grasp families, reach-to-grasp vs
manipulation as West & Hogan do, or a robot hand's own synergies vs the human synergy postures
retargeted onto it) span two K-dimensional subspaces of joint space.  Their principal angles
θ_1 ≤ … ≤ θ_K (``scipy.linalg.subspace_angles``) say how much of one space the other keeps:
θ = 0 is a shared direction, θ = 90° a direction the other fit cannot produce at all.  The mean
of cos²θ_i is a single similarity in [0, 1].  Loadings are compared as stored (for
``--standardize`` fits they live in standardised joint space: compare like with like).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import pandas as pd
from scipy.linalg import subspace_angles

from handpipe.schemas.errors import HandpipeError


def principal_angles(EA: np.ndarray, EB: np.ndarray) -> np.ndarray:
    """Principal angles (rad, ascending) between the column spaces of EA (J × Ka) and EB (J × Kb)."""
    return np.sort(subspace_angles(np.asarray(EA, dtype=np.float64), np.asarray(EB, dtype=np.float64)))


def check_same_joints(joints_a: Sequence[str], a: str, joints_b: Sequence[str], b: str) -> None:
    """Both fits over the same joints (any order), else one line naming what only each has."""
    ja, jb = set(joints_a), set(joints_b)
    if ja != jb:
        only_a, only_b = sorted(ja - jb), sorted(jb - ja)
        raise HandpipeError(f"compare-synergies: expected both fits over the same joints, found {only_a or 'none'} only in {a} "
                            f"and {only_b or 'none'} only in {b} (refit with the same `joints`)", param="joints")


def compare_loadings(EA: np.ndarray, joints_a: Sequence[str], EB: np.ndarray, joints_b: Sequence[str],
                     n_components: int, a: str = "A", b: str = "B") -> pd.DataFrame:
    """The ``synergy_comparison`` table for the first ``n_components`` columns of EA and EB (J × K each)."""
    ja, jb = list(joints_a), list(joints_b)
    check_same_joints(ja, a, jb, b)
    K = int(n_components)
    if not 1 <= K <= min(EA.shape[1], EB.shape[1]):
        raise HandpipeError(f"n_components={K}: expected 1..{min(EA.shape[1], EB.shape[1])}", param="n_components")
    perm = [jb.index(j) for j in ja]
    A = EA[:, :K]
    B = EB[perm, :K]
    theta = principal_angles(A, B)
    cos = np.cos(theta)
    comp = np.abs(np.sum(A * B, axis=0)) / (np.linalg.norm(A, axis=0) * np.linalg.norm(B, axis=0))
    return pd.DataFrame({
        "index": np.arange(1, K + 1),
        "principal_angle": theta,
        "principal_cosine": cos,
        "component_cosine": comp,
        "subspace_similarity": float(np.mean(cos ** 2)),
        "a": a, "b": b, "n_components": K, "n_joints": len(ja),
    })


# --------------------------------------------------------------------------- human synergies on a robot hand
def synergy_postures(syn, n_steps: int = 9, ranges: pd.DataFrame | None = None,
                     lower: np.ndarray | None = None, upper: np.ndarray | None = None,
                     n_components: int | None = None) -> np.ndarray:
    """Postures along each of the first ``n_components`` synergies (default: the fit's kept ones):
    c̄ + s⊙e_k·α for α evenly spaced over the synergy's range.

    The range is ``alpha_min/max_limits`` of a ``synergy_ranges`` table when known, else ±2 standard
    deviations (±2√λ_k); postures are clipped into the limits when given.  Returns (K·n_steps, J).
    """
    K = syn.n_components_ if n_components is None else int(n_components)
    out = []
    for k in range(K):
        lo = hi = np.nan
        if ranges is not None and k < len(ranges):
            lo, hi = float(ranges["alpha_min_limits"].iloc[k]), float(ranges["alpha_max_limits"].iloc[k])
        if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
            sd = float(np.sqrt(max(syn.eigenvalues_[k], 0.0)))
            lo, hi = -2 * sd, 2 * sd
        alpha = np.zeros((n_steps, K))
        alpha[:, k] = np.linspace(lo, hi, n_steps)
        out.append(syn.inverse_transform(alpha))
    P = np.vstack(out)
    if lower is not None and upper is not None:
        P = np.clip(P, lower, upper)
    return P


def map_postures(P: np.ndarray, joints: Sequence[str], human, robot, method: str = "dls",
                 per_finger: bool = False) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Human postures (rows of P over ``joints``) retargeted onto ``robot`` by fingertip IK (Ficuciello et al.).

    The robot is scaled finger by finger to the human finger lengths; the human open hand (all joints 0)
    is matched to the scaled robot at zero — one rigid fit for the hand (the open-hand calibration of the
    paper) or, with ``per_finger``, finger by finger (``retarget.finger_alignment``) — and every human
    fingertip is then a target.
    Returns (robot postures (n, n_robot_joints), fingertip residual per posture (m), fingers used).
    """
    from .retarget import solve_ik, subject_robot

    names = list(human.joint_names)
    missing = [j for j in names if j not in joints]
    if missing:
        raise HandpipeError(f"retarget_onto={robot.name}: expected fit A over the {human.name} joints, found no {', '.join(missing[:5])}",
                            param="retarget_onto")
    q_h = P[:, [list(joints).index(j) for j in names]]
    fingers = [f for f in robot.fingers if f in human.fingers]
    if len(fingers) < 2:
        raise HandpipeError(f"retarget_onto={robot.name}: expected a robot with at least 2 of the fingers {', '.join(human.fingers)}, "
                            f"found {', '.join(robot.fingers)}", param="retarget_onto")
    hl = human.finger_lengths()
    rs, fmap = subject_robot(robot, human, {f: hl[f] for f in fingers}, fingers, per_finger)
    fi_h = [list(human.fingers).index(f) for f in fingers]
    targets = fmap.apply(human.fingertips(q_h)[:, fi_h], fingers)
    res = solve_ik(rs, targets, fingers, q0=rs.zero(), method=method)
    return res.q, res.residual, fingers
