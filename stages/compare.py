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

from handpipe.pipeline.errors import HandpipeError


def principal_angles(EA: np.ndarray, EB: np.ndarray) -> np.ndarray:
    """Principal angles (rad, ascending) between the column spaces of EA (J × Ka) and EB (J × Kb)."""
    return np.sort(subspace_angles(np.asarray(EA, dtype=np.float64), np.asarray(EB, dtype=np.float64)))


def compare_loadings(EA: np.ndarray, joints_a: Sequence[str], EB: np.ndarray, joints_b: Sequence[str],
                     n_components: int, a: str = "A", b: str = "B") -> pd.DataFrame:
    """The ``synergy_comparison`` table for the first ``n_components`` columns of EA and EB (J × K each)."""
    ja, jb = list(joints_a), list(joints_b)
    if set(ja) != set(jb):
        only_a = sorted(set(ja) - set(jb))
        only_b = sorted(set(jb) - set(ja))
        raise HandpipeError(f"compare-synergies: expected both fits over the same joints, found {only_a or 'none'} only in {a} "
                            f"and {only_b or 'none'} only in {b} (refit with the same --joints)")
    K = int(n_components)
    if not 1 <= K <= min(EA.shape[1], EB.shape[1]):
        raise HandpipeError(f"--components: expected 1..{min(EA.shape[1], EB.shape[1])}, found {K}")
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
