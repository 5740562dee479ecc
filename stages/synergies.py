"""Postural synergies: PCA of a configuration matrix C (Ficuciello et al., Santello et al.).

``C`` has one row per grasp (e.g. the mean over subjects) or one row per frame.
The zero offset ``c̄`` is the mean row; the eigenpostures ``E = [e1 e2 …]`` are
the principal axes of ``C − c̄`` (covariance PCA) or of ``(C − c̄)/s`` with ``s``
the joint standard deviations (``standardize=True``: correlation PCA).

* weights of a posture: ``α = E⁺ (c − c̄) / s``  (E has orthonormal columns, so E⁺ = Eᵀ)
* posture from weights: ``ĉ = c̄ + s ⊙ (E α)``
* sign convention: each eigenposture is flipped so that the sum of its loadings
  is positive (the first synergy then closes the hand); when that sum is ~0 the
  largest-magnitude loading is made positive.  Reruns give identical files.

Two solvers give the same answer: ``"svd"`` (scikit-learn ``PCA``, full SVD of
the in-memory matrix) and ``"moments"`` (exact streaming mean/covariance in
float64, merged chunk by chunk with Chan's pairwise update, then ``eigh`` of the
J × J matrix).  The moments path reads any number of frames with memory bounded
by one chunk, and is what the CLI uses for frame-level fits of long recordings.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import pandas as pd
from sklearn.base import BaseEstimator, TransformerMixin

from handpipe.schemas.errors import HandpipeError

__all__ = ["Moments", "Synergies", "sign_convention", "weight_ranges", "reach_to_grasp"]


# --------------------------------------------------------------------------- moments
@dataclass
class Moments:
    """Count, mean and centred scatter matrix ``M2 = Σ (x − μ)(x − μ)ᵀ`` of a set of rows (float64)."""

    n: int
    mean: np.ndarray
    m2: np.ndarray
    min: np.ndarray
    max: np.ndarray

    @classmethod
    def zeros(cls, n_features: int) -> "Moments":
        return cls(0, np.zeros(n_features), np.zeros((n_features, n_features)),
                   np.full(n_features, np.inf), np.full(n_features, -np.inf))

    @classmethod
    def of(cls, X: np.ndarray) -> "Moments":
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2:
            raise ValueError(f"expected a 2-D array (frames × joints), found shape {X.shape}")
        if len(X) == 0:
            return cls.zeros(X.shape[1])
        mu = X.mean(axis=0)
        Xc = X - mu
        return cls(len(X), mu, Xc.T @ Xc, X.min(axis=0), X.max(axis=0))

    def __add__(self, other: "Moments") -> "Moments":
        if other.n == 0:
            return Moments(self.n, self.mean.copy(), self.m2.copy(), self.min.copy(), self.max.copy())
        if self.n == 0:
            return Moments(other.n, other.mean.copy(), other.m2.copy(), other.min.copy(), other.max.copy())
        n = self.n + other.n
        delta = other.mean - self.mean
        mean = self.mean + delta * (other.n / n)
        m2 = self.m2 + other.m2 + np.outer(delta, delta) * (self.n * other.n / n)
        return Moments(n, mean, m2, np.minimum(self.min, other.min), np.maximum(self.max, other.max))

    def __sub__(self, other: "Moments") -> "Moments":
        """The moments of the rows of ``self`` that are not in ``other`` (``other`` ⊆ ``self``); min/max are kept."""
        n = self.n - other.n
        if n < 0:
            raise ValueError("cannot remove more rows than there are")
        if other.n == 0:
            return self + Moments.zeros(len(self.mean))
        if n == 0:
            return Moments.zeros(len(self.mean))
        mean = (self.n * self.mean - other.n * other.mean) / n
        delta = other.mean - mean
        m2 = self.m2 - other.m2 - np.outer(delta, delta) * (n * other.n / self.n)
        return Moments(n, mean, m2, self.min.copy(), self.max.copy())

    def update(self, X: np.ndarray) -> "Moments":
        """Merge the rows of ``X`` in place (returns self)."""
        m = self + Moments.of(X)
        self.n, self.mean, self.m2, self.min, self.max = m.n, m.mean, m.m2, m.min, m.max
        return self

    @property
    def cov(self) -> np.ndarray:
        if self.n < 2:
            raise HandpipeError(f"expected at least 2 rows to estimate a covariance, found {self.n}")
        return self.m2 / (self.n - 1)

    @staticmethod
    def sum(items: Iterable["Moments"], n_features: int) -> "Moments":
        out = Moments.zeros(n_features)
        for m in items:
            out = out + m
        return out


# --------------------------------------------------------------------------- PCA
def sign_convention(components: np.ndarray) -> np.ndarray:
    """Flip rows of ``components`` (K × J) so their loading sum is positive (ties: largest |loading| positive)."""
    comp = np.array(components, dtype=np.float64, copy=True)
    s = comp.sum(axis=1)
    big = comp[np.arange(len(comp)), np.argmax(np.abs(comp), axis=1)]
    ref = np.where(np.abs(s) > 1e-6, s, big)
    comp *= np.where(ref < 0, -1.0, 1.0)[:, None]
    return comp


class Synergies(TransformerMixin, BaseEstimator):
    """Postural synergies (PCA) of a configuration matrix, scikit-learn style (get_params, clone, pipelines).

    Parameters
    ----------
    n_components : synergies kept for weights/reconstruction (None: all joints).
    standardize : PCA on the correlation matrix (joints scaled by their std, ddof=1) instead of the covariance.
    solver : ``"svd"`` (scikit-learn PCA on the in-memory matrix), ``"moments"`` (exact covariance, streaming)
             or ``"auto"`` (svd for ``fit``; ``partial_fit``/``fit_moments`` always use moments).

    Learned: ``mean_`` (J,) zero-offset posture c̄; ``scale_`` (J,) (1, or the joint std when standardized);
    ``components_`` (J_all × J) all eigenpostures as rows, ``eigenvalues_``, ``explained_variance_ratio_``;
    ``n_samples_``, ``data_min_``/``data_max_`` (J,), ``joint_names_``.
    """

    def __init__(self, n_components: int | None = None, standardize: bool = False, solver: str = "auto"):
        self.n_components = n_components
        self.standardize = standardize
        self.solver = solver

    # -- fitting ------------------------------------------------------------
    def _as_array(self, X, joint_names: Sequence[str] | None) -> tuple[np.ndarray, Sequence[str] | None]:
        """Rows as a float64 array (a DataFrame's columns name the joints unless ``joint_names`` does), checked."""
        if isinstance(X, pd.DataFrame):
            joint_names = list(X.columns) if joint_names is None else joint_names
            X = X.to_numpy(dtype=np.float64)
        X = np.asarray(X, dtype=np.float64)
        self._check_input(X)
        return X, joint_names

    def fit(self, X, joint_names: Sequence[str] | None = None) -> "Synergies":
        X, joint_names = self._as_array(X, joint_names)
        if self.solver == "moments":
            return self.fit_moments(Moments.of(X), joint_names)
        if self.solver not in ("auto", "svd"):
            raise ValueError(f"solver: expected 'auto', 'svd' or 'moments', found {self.solver!r}")
        from sklearn.decomposition import PCA

        mean = X.mean(axis=0)
        scale = self._scale_from_std(X.std(axis=0, ddof=1), joint_names) if self.standardize else np.ones(X.shape[1])
        Z = (X - mean) / scale
        pca = PCA(n_components=None, svd_solver="full").fit(Z)
        comps = pca.components_
        ev = pca.explained_variance_
        # sklearn drops components beyond min(n_samples, n_features); pad with the orthogonal complement
        if len(comps) < X.shape[1]:
            comps, ev = _complete_basis(comps, ev, X.shape[1])
        self._set(mean, scale, comps, ev, len(X), X.min(axis=0), X.max(axis=0), joint_names)
        return self

    def partial_fit(self, X, joint_names: Sequence[str] | None = None) -> "Synergies":
        """Merge a chunk of rows into the exact running moments and refresh the eigenpostures."""
        X, joint_names = self._as_array(X, joint_names)
        m = getattr(self, "moments_", None)
        self.moments_ = (m if m is not None else Moments.zeros(X.shape[1])) + Moments.of(X)
        if self.moments_.n >= 2:
            self.fit_moments(self.moments_, joint_names if joint_names is not None else getattr(self, "joint_names_", None))
        return self

    def fit_moments(self, moments: Moments, joint_names: Sequence[str] | None = None) -> "Synergies":
        """Fit from exact moments (count, mean, scatter) — e.g. accumulated over Parquet row groups."""
        cov = moments.cov
        J = len(moments.mean)
        if self.standardize:
            scale = self._scale_from_std(np.sqrt(np.clip(np.diag(cov), 0, None)), joint_names)
            cov = cov / np.outer(scale, scale)
        else:
            scale = np.ones(J)
        w, V = np.linalg.eigh((cov + cov.T) / 2)
        order = np.argsort(w)[::-1]
        ev = np.clip(w[order], 0.0, None)
        self.moments_ = moments
        self._set(moments.mean.copy(), scale, V[:, order].T, ev, moments.n, moments.min, moments.max, joint_names)
        return self

    def _check_input(self, X: np.ndarray) -> None:
        if X.ndim != 2 or X.shape[0] < 2:
            raise HandpipeError(f"expected a configuration matrix with at least 2 rows, found shape {X.shape}")
        if not np.isfinite(X).all():
            bad = int((~np.isfinite(X)).any(axis=1).sum())
            raise HandpipeError(f"expected finite joint angles, found {bad} rows with NaN/inf (drop or quarantine them first)")

    @staticmethod
    def _scale_from_std(std: np.ndarray, joint_names) -> np.ndarray:
        zero = std <= 1e-12
        if zero.any():
            names = [joint_names[i] if joint_names is not None else f"#{i}" for i in np.flatnonzero(zero)]
            raise HandpipeError(f"standardize=True: expected every joint to vary, found constant joint(s) {names} "
                                "(drop them with `joints` or fit on the covariance)", param=("standardize", "joints"))
        return std

    def _set(self, mean, scale, comps, ev, n, dmin, dmax, joint_names) -> None:
        J = len(mean)
        self.mean_ = np.asarray(mean, dtype=np.float64)
        self.scale_ = np.asarray(scale, dtype=np.float64)
        self.components_ = sign_convention(comps)
        self.eigenvalues_ = np.asarray(ev, dtype=np.float64)
        total = self.eigenvalues_.sum()
        self.explained_variance_ratio_ = self.eigenvalues_ / total if total > 0 else np.zeros(J)
        self.n_samples_ = int(n)
        self.data_min_ = np.asarray(dmin, dtype=np.float64)
        self.data_max_ = np.asarray(dmax, dtype=np.float64)
        self.joint_names_ = list(joint_names) if joint_names is not None else [f"x{i}" for i in range(J)]
        k = self.n_components if self.n_components is not None else J
        if not 1 <= k <= J:
            raise HandpipeError(f"n_components={k}: expected 1..{J} (the number of joints)", param="n_components")
        self.n_components_ = int(k)

    # -- using ----------------------------------------------------------------
    @property
    def basis_(self) -> np.ndarray:
        """E: J × K matrix of the kept eigenpostures as columns."""
        return self.components_[: self.n_components_].T

    def transform(self, X, n_components: int | None = None) -> np.ndarray:
        """α = E⁺ (c − c̄)/s for each row (n × K)."""
        X = np.asarray(X, dtype=np.float64)
        k = n_components or self.n_components_
        E = self.components_[:k].T
        return ((X - self.mean_) / self.scale_) @ np.linalg.pinv(E).T

    def inverse_transform(self, alpha) -> np.ndarray:
        """ĉ = c̄ + s ⊙ (E α) (uses as many eigenpostures as α has columns)."""
        alpha = np.atleast_2d(np.asarray(alpha, dtype=np.float64))
        k = alpha.shape[1]
        return self.mean_ + (alpha @ self.components_[:k]) * self.scale_

    def reconstruction_error(self, X, n_components: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Per row: RMS and max |c − ĉ| over joints (rad) with the first K synergies."""
        X = np.asarray(X, dtype=np.float64)
        err = X - self.inverse_transform(self.transform(X, n_components))
        return np.sqrt(np.mean(err ** 2, axis=1)), np.max(np.abs(err), axis=1)

    # -- tables ---------------------------------------------------------------
    def to_frame(self) -> pd.DataFrame:
        """The ``synergies`` table: one row per (component, joint); the zero offset in ``mean``/``scale``."""
        J = len(self.mean_)
        comp = np.repeat(np.arange(1, J + 1), J)
        cum = np.cumsum(self.explained_variance_ratio_)
        return pd.DataFrame({
            "component": comp,
            "joint": np.tile(np.asarray(self.joint_names_, dtype=object), J),
            "loading": self.components_.reshape(-1),
            "explained_variance_ratio": self.explained_variance_ratio_[comp - 1],
            "cumulative_explained_variance_ratio": cum[comp - 1],
            "eigenvalue": self.eigenvalues_[comp - 1],
            "kept": comp <= self.n_components_,
            "mean": np.tile(self.mean_, J),
            "scale": np.tile(self.scale_, J),
        })

    @classmethod
    def from_frame(cls, df: pd.DataFrame, n_components: int | None = None) -> "Synergies":
        """Rebuild a fitted estimator from a ``synergies`` table (as written by ``to_frame``)."""
        for c in ("component", "joint", "loading", "eigenvalue", "mean", "scale"):
            if c not in df.columns:
                raise HandpipeError(f"synergies table: expected column {c!r}, found columns {list(df.columns)}")
        df = df.sort_values(["component"], kind="stable")
        comps = sorted(df["component"].unique())
        joints = list(df[df["component"] == comps[0]]["joint"])
        L = np.vstack([df[df["component"] == k].set_index("joint").loc[joints, "loading"].to_numpy() for k in comps])
        first = df[df["component"] == comps[0]].set_index("joint").loc[joints]
        ev = df.groupby("component")["eigenvalue"].first().loc[comps].to_numpy()
        kept = int(df.loc[df["kept"].astype(bool), "component"].max()) if "kept" in df.columns and df["kept"].astype(bool).any() else len(comps)
        self = cls(n_components=n_components or kept, standardize=bool((first["scale"] != 1).any()))
        self.mean_ = first["mean"].to_numpy(dtype=np.float64)
        self.scale_ = first["scale"].to_numpy(dtype=np.float64)
        self.components_ = L
        self.eigenvalues_ = ev
        total = ev.sum() if len(comps) == len(joints) else np.nan
        self.explained_variance_ratio_ = (df.groupby("component")["explained_variance_ratio"].first().loc[comps].to_numpy()
                                          if "explained_variance_ratio" in df.columns else ev / total)
        self.joint_names_ = joints
        self.n_components_ = min(self.n_components, len(comps))
        self.n_samples_ = -1
        self.data_min_ = np.full(len(joints), np.nan)
        self.data_max_ = np.full(len(joints), np.nan)
        return self


def _complete_basis(comps: np.ndarray, ev: np.ndarray, J: int) -> tuple[np.ndarray, np.ndarray]:
    """Extend K < J orthonormal rows to a full orthonormal basis (zero-variance directions)."""
    q, _ = np.linalg.qr(np.vstack([comps, np.eye(J)]).T)
    extra = q[:, len(comps):J].T
    return np.vstack([comps, extra]), np.concatenate([ev, np.zeros(J - len(comps))])


# --------------------------------------------------------------------------- ranges
def weight_ranges(syn: Synergies, lower: np.ndarray | None, upper: np.ndarray | None,
                  alpha_data: np.ndarray | None = None) -> pd.DataFrame:
    """Range of each kept synergy weight that keeps ĉ = c̄ + s⊙E α inside the joint limits.

    ``alpha_min/max_limits``: synergy k alone (other weights 0), the paper's minimum/maximum
    configurations — every joint j gives one linear inequality l_j ≤ c̄_j + s_j e_jk α_k ≤ u_j,
    so the feasible set is an interval.  ``alpha_min/max_polytope``: the extreme α_k over the
    whole polytope of K weights that keeps every joint inside its limits (linear programs).
    NaN when no limits are known or the zero offset itself violates them.
    """
    K = syn.n_components_
    E = syn.components_[:K].T * syn.scale_[:, None]  # J × K: joint change per unit weight
    # joints that never move (e.g. unmeasured CMC joints at 0) get loadings of ~1e-18 from the eigensolver:
    # they are zero, not a constraint that pins the weight to 0 when the joint sits on its limit
    E = np.where(np.abs(E) <= 1e-9 * np.abs(E).max(axis=0, keepdims=True), 0.0, E)
    out = {"component": np.arange(1, K + 1)}
    nan = np.full(K, np.nan)
    cols = {c: nan.copy() for c in ("alpha_min_limits", "alpha_max_limits", "alpha_min_polytope", "alpha_max_polytope")}
    lim_min = np.full(K, None, dtype=object)
    lim_max = np.full(K, None, dtype=object)
    if lower is not None and upper is not None:
        lo = np.asarray(lower, dtype=np.float64) - syn.mean_
        hi = np.asarray(upper, dtype=np.float64) - syn.mean_
        for k in range(K):
            d = E[:, k]
            with np.errstate(divide="ignore", invalid="ignore"):
                a = np.where(d > 0, lo / d, np.where(d < 0, hi / d, -np.inf))
                b = np.where(d > 0, hi / d, np.where(d < 0, lo / d, np.inf))
            zero_ok = np.all((lo[d == 0] <= 0) & (hi[d == 0] >= 0))
            amin, amax = np.max(a), np.min(b)
            if zero_ok and amin <= amax:
                cols["alpha_min_limits"][k], cols["alpha_max_limits"][k] = amin, amax
                if np.isfinite(amin):
                    lim_min[k] = syn.joint_names_[int(np.argmax(a))]
                if np.isfinite(amax):
                    lim_max[k] = syn.joint_names_[int(np.argmin(b))]
        _polytope(E, lo, hi, cols)
    out.update(cols)
    out["limiting_joint_min"] = lim_min
    out["limiting_joint_max"] = lim_max
    if alpha_data is not None and len(alpha_data):
        out["alpha_min_data"] = np.min(alpha_data, axis=0)[:K]
        out["alpha_max_data"] = np.max(alpha_data, axis=0)[:K]
    else:
        out["alpha_min_data"], out["alpha_max_data"] = nan.copy(), nan.copy()
    return pd.DataFrame(out)


def _polytope(E: np.ndarray, lo: np.ndarray, hi: np.ndarray, cols: dict) -> None:
    from scipy.optimize import linprog

    K = E.shape[1]
    fin_hi, fin_lo = np.isfinite(hi), np.isfinite(lo)
    A = np.vstack([E[fin_hi], -E[fin_lo]])
    b = np.concatenate([hi[fin_hi], -lo[fin_lo]])
    for k in range(K):
        for sense, key in ((1.0, "alpha_min_polytope"), (-1.0, "alpha_max_polytope")):
            c = np.zeros(K)
            c[k] = sense
            r = linprog(c, A_ub=A, b_ub=b, bounds=[(None, None)] * K, method="highs")
            if r.status == 0:
                cols[key][k] = r.x[k]
            elif r.status == 3:  # unbounded along this synergy
                cols[key][k] = -np.inf * sense


# --------------------------------------------------------------------------- reach to grasp
# samples of one reach-to-grasp trajectory: 1e4 Hz for 10 s, 100 Hz for 1,000 s (the default: 61); each sample
# holds K weights and J joints per grasp, so the limit keeps a fit's trajectories to megabytes, not gigabytes
MAX_TRAJECTORY_SAMPLES = 100_000


def trajectory_samples(t_open: float, t_close: float, rate: float) -> int:
    """Samples of one trajectory of ``reach_to_grasp`` (both ends included)."""
    return max(int(round(t_open * rate)), 1) + max(int(round(t_close * rate)), 1) + 1


def check_trajectory_size(t_open: float, t_close: float, rate: float) -> int:
    """``trajectory_samples``, or a one-line error naming the parameters when it exceeds MAX_TRAJECTORY_SAMPLES
    (raised before anything is allocated)."""
    n = trajectory_samples(t_open, t_close, rate)
    if n > MAX_TRAJECTORY_SAMPLES:
        raise HandpipeError(f"rate={rate:g} (Hz) x t_open={t_open:g} + t_close={t_close:g} (s) would give {n:,} samples per "
                            f"trajectory; expected at most {MAX_TRAJECTORY_SAMPLES:,} (lower the rate or the durations)",
                            param=("rate", "t_open", "t_close"))
    return n


def reach_to_grasp(syn: Synergies, alpha_grasp: np.ndarray, alpha_open: np.ndarray,
                   t_open: float = 3.0, t_close: float = 3.0, rate: float = 10.0) -> dict[str, np.ndarray]:
    """Synergy-space reach-to-grasp (Ficuciello et al. §5.2), by linear interpolation.

    From the zero offset (α = 0) the hand opens to ``alpha_open`` in ``t_open`` s, then closes to
    each grasp's ``alpha_grasp`` row in ``t_close`` s.  Sampled at ``rate`` Hz (both ends included).
    Returns arrays for all grasps stacked: ``row`` (index into alpha_grasp), ``t`` (s), ``phase``
    ("open"/"close"), ``alpha`` (n × K) and ``joints`` (n × J, ĉ = c̄ + s⊙Eα).
    """
    alpha_grasp = np.atleast_2d(np.asarray(alpha_grasp, dtype=np.float64))
    alpha_open = np.asarray(alpha_open, dtype=np.float64).reshape(1, -1)
    check_trajectory_size(t_open, t_close, rate)
    n_open = max(int(round(t_open * rate)), 1)
    n_close = max(int(round(t_close * rate)), 1)
    s_open = np.arange(n_open) / n_open               # 0 … <1 : zero offset → open hand
    s_close = np.arange(n_close + 1) / n_close         # 0 … 1  : open hand → grasp
    G, K = alpha_grasp.shape
    a_open = s_open[:, None] * alpha_open                                            # n_open × K
    a_close = alpha_open[None] + s_close[None, :, None] * (alpha_grasp[:, None, :] - alpha_open[None])  # G × n_close+1 × K
    alpha = np.concatenate([np.broadcast_to(a_open, (G, n_open, K)), a_close], axis=1)
    T = n_open + n_close + 1
    t = np.concatenate([s_open * t_open, t_open + s_close * t_close])
    phase = np.array(["open"] * n_open + ["close"] * (n_close + 1), dtype=object)
    alpha = alpha.reshape(G * T, K)
    return {
        "row": np.repeat(np.arange(G), T),
        "t": np.tile(t, G),
        "phase": np.tile(phase, G),
        "alpha": alpha,
        "joints": syn.inverse_transform(alpha),
    }
