"""Rigid (Kabsch) and similarity (Umeyama) fits of corresponding 3-D points: the one rigid fit of handpipe
(the RGB-D palm frame and the open-hand alignment of retargeting both use it)."""
from __future__ import annotations

import numpy as np


def kabsch(P: np.ndarray, Q: np.ndarray, w: np.ndarray | None = None, scale: bool = False):
    """Batched weighted least-squares rigid (or similarity, ``scale=True``: Umeyama) fit Q ≈ s·R·P + t.

    P, Q: (..., n, 3); w: (..., n) non-negative weights (0 = ignore the point; NaN points must have w = 0).
    Returns R (..., 3, 3), t (..., 3), rms (...) weighted RMS residual (m) — and s (...) if ``scale``.
    """
    P = np.asarray(P, float)
    Q = np.asarray(Q, float)
    if w is None:
        w = np.ones(P.shape[:-1])
    w = np.asarray(w, float)
    P = np.where(w[..., None] > 0, P, 0.0)
    Q = np.where(w[..., None] > 0, Q, 0.0)
    W = np.maximum(w.sum(-1), 1e-300)
    mp = np.einsum("...n,...nk->...k", w, P) / W[..., None]
    mq = np.einsum("...n,...nk->...k", w, Q) / W[..., None]
    Pc, Qc = P - mp[..., None, :], Q - mq[..., None, :]
    H = np.einsum("...n,...ni,...nj->...ij", w, Pc, Qc)
    U, S, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("...ji,...kj->...ik", Vt, U)))
    d = np.where(d == 0, 1.0, d)
    D = np.ones(H.shape[:-1])
    D[..., 2] = d
    R = np.einsum("...ji,...j,...kj->...ik", Vt, D, U)  # V · diag(1,1,d) · Uᵀ
    if scale:
        var = np.einsum("...n,...nk,...nk->...", w, Pc, Pc)
        s = (S[..., 0] + S[..., 1] + S[..., 2] * d) / np.maximum(var, 1e-300)
    else:
        s = np.ones(H.shape[:-2])
    t = mq - s[..., None] * np.einsum("...ij,...j->...i", R, mp)
    res = Q - (s[..., None, None] * np.einsum("...ij,...nj->...ni", R, P) + t[..., None, :])
    rms = np.sqrt(np.einsum("...n,...nk,...nk->...", w, res, res) / W)
    return (R, t, rms, s) if scale else (R, t, rms)
