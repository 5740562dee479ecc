"""Which joints matter: joint importance from the first principal components (Cobos et al. §III).

PCA is done on the **covariance** matrix of the joint angles (as in the paper).  With
eigenvalues λ_1 ≥ … and unit eigenvectors e_k, keep m components (default 5, the paper's
choice, or the smallest m whose cumulative explained variance reaches a threshold) and weight
each by its share of the kept variance, w_k = λ_k / Σ_{i≤m} λ_i.  Methods:

* ``cobos`` — weighted standardisation: the standardised (rescaled) loading
  r_jk = e_jk·√λ_k / σ_j is the correlation between joint j and component k; the importance
  is I_j = Σ_{k≤m} w_k·|r_jk|.  (The paper names "weight components" e_jk and "standard
  components (rescaled components)" r_jk and a "weighted standardisation" of them without
  printing the formula; this is our reading, stated here so it can be checked.)
* ``communality`` — h²_j = Σ_{k≤m} r_jk²: the fraction of joint j's variance the m kept
  components reproduce.
* ``loading`` — I_j = Σ_{k≤m} w_k·|e_jk|: raw covariance loadings, which favour joints with a
  large range of motion (the ones that dominate reconstruction errors in radians).

Constant joints (σ_j = 0) get importance 0.  Rank 1 is the most important; ties keep the
table's joint order.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import pandas as pd

from handpipe.schemas.errors import HandpipeError

METHODS = ("cobos", "communality", "loading")


def n_components_for(eigenvalues: np.ndarray, n_components: int | None = 5,
                     variance_threshold: float | None = None) -> int:
    """m: fixed (default 5, clipped to the number of joints) or the smallest m reaching the threshold."""
    ev = np.clip(np.asarray(eigenvalues, dtype=np.float64), 0, None)
    if variance_threshold is not None:
        if not 0 < variance_threshold <= 1:
            raise HandpipeError(f"variance_threshold={variance_threshold}: expected a fraction in (0, 1]", param="variance_threshold")
        cum = np.cumsum(ev) / ev.sum()
        return int(np.searchsorted(cum, variance_threshold - 1e-12) + 1)
    if n_components is None or n_components < 1:
        raise HandpipeError(f"rank_components={n_components}: expected a positive integer", param="rank_components")
    return int(min(n_components, len(ev)))


def joint_importance(cov: np.ndarray, n_components: int | None = 5, variance_threshold: float | None = None,
                     method: str = "cobos") -> tuple[np.ndarray, int]:
    """Importance of each joint (see module doc) and the number of components used."""
    if method not in METHODS:
        raise HandpipeError(f"rank_method={method!r}: expected one of {', '.join(METHODS)}", param="rank_method")
    cov = (np.asarray(cov, dtype=np.float64) + np.asarray(cov, dtype=np.float64).T) / 2
    w, V = np.linalg.eigh(cov)
    order = np.argsort(w)[::-1]
    lam, E = np.clip(w[order], 0, None), V[:, order]
    m = n_components_for(lam, n_components, variance_threshold)
    lam, E = lam[:m], E[:, :m]
    wk = lam / lam.sum() if lam.sum() > 0 else np.full(m, 1.0 / m)
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(sd[:, None] > 0, E * np.sqrt(lam)[None, :] / sd[:, None], 0.0)
    if method == "cobos":
        imp = np.abs(r) @ wk
    elif method == "communality":
        imp = (r ** 2).sum(axis=1)
    else:
        imp = np.abs(E) @ wk
    return imp, m


def rank_joints(cov: np.ndarray, joint_names: Sequence[str], n_components: int | None = 5,
                variance_threshold: float | None = None, methods: Sequence[str] = METHODS) -> pd.DataFrame:
    """The ``joint_ranking`` table: one row per (method, joint), rank 1 = most important."""
    rows = []
    for method in methods:
        imp, m = joint_importance(cov, n_components, variance_threshold, method)
        order = np.lexsort((np.arange(len(imp)), -imp))  # descending importance, ties by joint order
        rank = np.empty(len(imp), dtype=np.int64)
        rank[order] = np.arange(1, len(imp) + 1)
        rows.append(pd.DataFrame({"joint": list(joint_names), "importance": imp, "rank": rank,
                                  "method": method, "n_components": m}))
    return pd.concat(rows, ignore_index=True).sort_values(["method", "rank"], kind="stable").reset_index(drop=True)


def ranked_order(table: pd.DataFrame, method: str = "cobos") -> list[str]:
    """Joint names by rank for one method of a ``joint_ranking`` table."""
    t = table[table["method"] == method].sort_values("rank")
    return list(t["joint"])
