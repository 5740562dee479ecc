"""The hand frame from keypoints, mirroring of left hands, bone lengths.

Hand frame (``canonical21.json`` → ``palm``), axes as the hand model's (human24, the RGB-D palm frame):
origin at the wrist; y from the wrist towards the middle MCP; x across the palm from the index MCP
towards the little MCP, made orthogonal to y; z = x × y, the back of a right hand.  Left hands are
mirrored first (x → −x in the source frame), so every hand in the hand frame is a right hand.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handpipe.schemas import KeypointLayout

MIRROR = np.diag([-1.0, 1.0, 1.0])


@dataclass
class HandFrames:
    R: np.ndarray         # (N, 3, 3) source → hand rotation: p_hand = R·(M·p_src) + t, M = MIRROR for mirrored rows else I
    t: np.ndarray         # (N, 3) m
    hand_xyz: np.ndarray  # (N, J, 3) keypoints in the hand frame (m)
    ok: np.ndarray        # (N,) the palm points were all finite and not degenerate


def mirror(xyz: np.ndarray, mirrored: np.ndarray) -> np.ndarray:
    """x → −x on the rows flagged ``mirrored`` (left hands into the right-hand convention)."""
    out = np.array(xyz, float)
    out[mirrored, ..., 0] *= -1.0
    return out


def hand_frames(xyz_src: np.ndarray, mirrored: np.ndarray, layout: KeypointLayout) -> HandFrames:
    """Per frame, the hand frame of (N, J, 3) source keypoints (NaN = missing)."""
    P = mirror(xyz_src, mirrored)
    pm = layout.palm
    o = P[:, layout.index(pm["origin"])]
    y = P[:, layout.index(pm["y_towards"])] - o
    v = P[:, layout.index(pm["x_to"])] - P[:, layout.index(pm["x_from"])]
    with np.errstate(invalid="ignore", divide="ignore"):
        ny = np.linalg.norm(y, axis=1)
        y = y / ny[:, None]
        x = v - np.einsum("ij,ij->i", v, y)[:, None] * y
        nx = np.linalg.norm(x, axis=1)
        x = x / nx[:, None]
    z = np.cross(x, y)
    # rows of R are the hand axes in source coordinates: p_hand = R (p - o)
    R = np.stack([x, y, z], axis=1)
    ok = np.isfinite(R).all(axis=(1, 2)) & (ny > 1e-6) & (nx > 1e-6)
    R[~ok] = np.nan
    t = -np.einsum("nij,nj->ni", R, o)
    hand = np.einsum("nij,nkj->nki", R, P) + t[:, None, :]
    return HandFrames(R, t, hand, ok)


def bone_lengths(xyz: np.ndarray, layout: KeypointLayout) -> np.ndarray:
    """(N, J, 3) → (N, n_bones) m, bones in ``layout.bones`` order (NaN where an end is missing)."""
    b = np.array(layout.bones)
    return np.linalg.norm(xyz[:, b[:, 1]] - xyz[:, b[:, 0]], axis=2)
