"""Fingertip workspace sampling with manipulability (the clouds of the DexCo and modular-hand papers).

Streamed: the rows are produced finger by finger, ``chunk`` joint-space samples at a time, so memory holds one
chunk whatever the number of samples (the CLI writes each block into the Parquet file as it comes).  The fingers
are independent chains, so each finger is computed from its own chain only:

- ``uniform``: n configurations uniform in the joint limits, the same for every finger (sample i is one hand
  configuration; drawn chunk after chunk from one generator of ``seed``, the values of ``HandModel.random_q(n, seed)``);
- ``grid``: per finger a regular grid over the joints of its chain, k points per joint with k^(joints of the chain)
  about n (at least 2 per joint); joints outside the chain are NaN in that finger's rows.
"""
from __future__ import annotations

import math
from typing import Iterator

import numpy as np
import pandas as pd

from handpipe.schemas.errors import InputError

from .handmodel import HandModel
from .retarget import finger_manipulability

MAX_SAMPLES = 10**7      # per finger: 5 fingers × 10^7 rows ≈ 2-3 GB of Parquet, minutes of FK; memory stays at one chunk
CHUNK = 65536            # samples per block (FK, Jacobian and one Parquet row group)


def grid_points(n_joints: int, n: int) -> int:
    """Points per joint of a grid over ``n_joints`` joints with about ``n`` points: the k ≥ 2 whose k^n_joints is
    nearest to n (in ratio)."""
    if n_joints == 0:
        return 1
    k = max(2, int(math.floor(n ** (1.0 / n_joints) + 1e-9)))
    return min((k, k + 1), key=lambda c: abs(math.log(c ** n_joints / n)))


def plan_workspace(hand: HandModel, n: int, method: str = "uniform", max_samples: int = MAX_SAMPLES) -> dict:
    """What ``iter_workspace`` will produce, before anything is computed: per finger the samples (and, for a grid,
    the points per joint), the total rows, and notes (a grid larger than ``n``; fingers with fewer than 3 joints,
    whose σ1 and σ2 are 0 everywhere).  A grid that cannot stay within ``max_samples`` per finger is an InputError."""
    if method not in ("uniform", "grid"):
        raise ValueError(f"method must be 'uniform' or 'grid', found {method!r}")
    if not 1 <= n <= max_samples:
        raise InputError(f"samples={n}: expected 1..{max_samples:,} joint-space samples", param="samples")
    per: dict[str, dict] = {}
    notes: list[str] = []
    for ch in hand.chains:
        m = len(ch.vars)
        if method == "grid":
            k = grid_points(m, n)
            size = k ** m
            if size > max_samples:
                raise InputError(f"grid: the {ch.finger} chain has {m} joints, so even 2 points per joint make {size:,} "
                                 f"samples, more than {max_samples:,}; expected a hand with fewer joints per finger "
                                 "(or uniform samples: leave out --grid)", param="grid")
            if k == 2 and size > n:
                notes.append(f"grid: the {ch.finger} chain has {m} joints, so even 2 points per joint give {size:,} "
                             f"samples, more than samples={n:,}")
            per[ch.finger] = {"joints": m, "points_per_joint": k, "samples": size}
        else:
            per[ch.finger] = {"joints": m, "samples": n}
    few = [f"{ch.finger} ({len(ch.vars)})" for ch in hand.chains if len(ch.vars) < 3]
    if few:
        notes.append("sigma1 = sigma2 = 0 everywhere for fingers with fewer than 3 joints, whose fingertip cannot move in "
                     f"every direction (the 3 x n Jacobian has rank < 3): {', '.join(few)}")
    return {"method": method, "fingers": per, "rows": sum(p["samples"] for p in per.values()), "notes": notes}


def _grid_block(lo: np.ndarray, hi: np.ndarray, k: int, start: int, stop: int) -> np.ndarray:
    """Rows start..stop-1 of the grid over joints with limits lo, hi and k points each (first joint slowest)."""
    idx = np.arange(start, stop, dtype=np.int64)
    m = len(lo)
    out = np.empty((len(idx), m))
    for j in range(m - 1, -1, -1):
        out[:, j] = np.linspace(lo[j], hi[j], k)[idx % k]
        idx //= k
    return out


def iter_workspace(hand: HandModel, n: int = 20000, seed: int = 0, method: str = "uniform",
                   chunk: int | None = None, max_samples: int = MAX_SAMPLES) -> Iterator[pd.DataFrame]:
    """The workspace rows block by block, ordered by finger (the hand's order) then sample: finger, sample,
    fingertip x, y, z (m, hand frame), σ1 = 1/cond(J), σ2 = sqrt(det(J·Jᵀ)) of that finger's translational
    Jacobian, and the joint values (rad; prismatic m; NaN for joints outside the finger's chain in a grid)."""
    plan = plan_workspace(hand, n, method, max_samples)
    chunk = chunk or CHUNK
    lower, upper = np.asarray(hand.lower, float), np.asarray(hand.upper, float)
    mid = np.where(np.isfinite(lower + upper), 0.5 * (lower + upper), 0.0)
    for ch in hand.chains:
        f = ch.finger
        total = plan["fingers"][f]["samples"]
        rng = np.random.default_rng(seed)   # the same configurations for every finger
        for s in range(0, total, chunk):
            e = min(s + chunk, total)
            if method == "uniform":
                q = lower + rng.random((e - s, hand.n_joints)) * (upper - lower)
                shown = q
            else:
                v = ch.vars
                q = np.broadcast_to(mid, (e - s, hand.n_joints)).copy()
                q[:, v] = _grid_block(lower[v], upper[v], plan["fingers"][f]["points_per_joint"], s, e)
                shown = np.full_like(q, np.nan)
                shown[:, v] = q[:, v]
            tip = hand._chain_fk(ch, q)[0]
            s1, s2 = finger_manipulability(hand, q, [f])[f]
            d = {"finger": np.full(e - s, f, dtype=object), "sample": np.arange(s, e, dtype=np.int64),
                 "x": tip[:, 0], "y": tip[:, 1], "z": tip[:, 2], "sigma1": s1, "sigma2": s2}
            for j, name in enumerate(hand.joint_names):
                d[name] = shown[:, j]
            yield pd.DataFrame(d)


def sample_workspace(hand: HandModel, n: int = 20000, seed: int = 0, method: str = "uniform",
                     chunk: int | None = None) -> pd.DataFrame:
    """All of ``iter_workspace`` as one DataFrame (small n: tests, the Python API)."""
    return pd.concat(list(iter_workspace(hand, n, seed, method, chunk)), ignore_index=True)
