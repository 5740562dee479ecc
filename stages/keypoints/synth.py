"""Synthetic 3D keypoints from known joint angles: what a tracker would report of a simulated hand.

FK of each subject's scaled hand model to the 21 keypoints, placed in a camera frame by a hand pose that
drifts smoothly along each trial (the hand 0.45 m in front of the camera, palm towards it, a few degrees
and centimetres of slow motion), plus isotropic Gaussian noise per coordinate.  Left-handed subjects are
the mirror image (x → −x in the camera frame) of the same hand.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from handpipe.schemas import HUMAN24_JOINTS, KeypointLayout, load_keypoint_layout

from ..handmodel import HandModel
from .fk import keypoints21


def _rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rodrigues, batched (N, 3) → (N, 3, 3)."""
    th = np.linalg.norm(v, axis=1)
    k = v / np.where(th > 0, th, 1.0)[:, None]
    K = np.zeros((len(v), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 0] = -k[:, 2], k[:, 1], k[:, 2]
    K[:, 1, 2], K[:, 2, 0], K[:, 2, 1] = -k[:, 0], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def hand_poses(t: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Camera ← hand rotations (N, 3, 3) and translations (N, 3) along one trial (times ``t``, s)."""
    # base: fingers up in the image (camera −y), back of the hand away from the camera (+z)
    R0 = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    tilt = _rotvec_to_matrix(rng.normal(0, np.deg2rad(10), (1, 3)))[0]
    f = rng.uniform(0.1, 0.3, 3)
    ph = rng.uniform(0, 2 * np.pi, 3)
    wob = np.deg2rad(6.0) * np.sin(2 * np.pi * f[None] * t[:, None] + ph[None])
    R = tilt @ R0 @ _rotvec_to_matrix(wob)
    p0 = np.array([rng.normal(0, 0.03), rng.normal(0.05, 0.03), rng.uniform(0.40, 0.50)])
    drift = 0.02 * np.sin(2 * np.pi * 0.5 * f[None] * t[:, None] + ph[None, ::-1])
    return R, p0 + drift


def keypoints_from_joints(joints: pd.DataFrame, models: Mapping[str, HandModel], noise_m: float,
                          rng: np.random.Generator, left_subjects: Sequence[str] = (),
                          layout: KeypointLayout | None = None) -> pd.DataFrame:
    """Rows of ``joints`` (subject, session, trial, frame, t, grasp, object, phase + the human24 joints, rad)
    → a keypoint CSV table: the id columns, ``hand``, then ``<joint>_x/_y/_z`` in the camera frame (m)."""
    layout = layout or load_keypoint_layout()
    joints = joints.reset_index(drop=True)
    N = len(joints)
    xyz = np.empty((N, layout.n, 3))
    keys = joints[["subject", "session", "trial"]].astype(str).agg("\x1f".join, axis=1).to_numpy()
    for k in pd.unique(keys):
        rows = np.flatnonzero(keys == k)
        s = str(joints.at[rows[0], "subject"])
        P = keypoints21(models[s], joints.loc[rows, list(HUMAN24_JOINTS)].to_numpy(float), layout)
        R, p = hand_poses(joints.loc[rows, "t"].to_numpy(float), rng)
        xyz[rows] = np.einsum("nij,nkj->nki", R, P) + p[:, None, :]
    xyz += rng.normal(0.0, noise_m, xyz.shape)
    left = joints["subject"].astype(str).isin(set(left_subjects)).to_numpy()
    xyz[left, :, 0] *= -1.0
    out = joints[[c for c in ("subject", "session", "trial", "frame", "t", "grasp", "object", "phase") if c in joints]].copy()
    out["hand"] = np.where(left, "left", "right")
    cols = {f"{n}_{a}": xyz[:, j, k] for j, n in enumerate(layout.names) for k, a in enumerate("xyz")}
    return pd.concat([out, pd.DataFrame(cols)], axis=1)
