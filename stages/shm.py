"""Simplified hand models (SHM, Cobos et al. §IV): k independent joints, the rest computed from them.

An SHM with k DoF keeps k **independent** joints; each **dependent** joint is an affine
function of them, ``q_D = A q_I + b``, fit on training data by least squares — which, for the
whole training set, is exactly the conditional-mean map ``A = S_DI S_II⁺``, ``b = μ_D − A μ_I``
computed from the (count, mean, scatter) moments.  So fitting and the exact RMS errors on held-out
data need only moments per (subject, trial, block, grasp family) group: one streaming pass over
any number of frames.  A second pass measures the max joint error and (on an evenly spaced
sample of frames) the fingertip position error through forward kinematics of the hand model.

Models built (``models``):

* ``k1 … kN`` — the mandatory joints of the paper first (index PIP, thumb TMC abd/add, index MCP
  abd/add: in every model of ≥ 3 DoF, and the first 1–2 of them for k = 1, 2), then
  ``selection="greedy"`` (default): forward selection of the joint that most reduces the
  reconstruction error on all rows, or ``selection="ranking"``: joints in the order of the
  ``joint_ranking`` table (method ``rank_method``, the paper's idea).  Both are nested (model
  k ⊂ model k+1).  Greedy is the default because it is much better on held-out subjects: on West
  & Hogan's reach-to-grasp data (7 subjects, 23 glove DoF, leave one subject out) 9 independent
  joints reconstruct the hand with 6.1° RMS (greedy) vs 10.2° (ranking).  Like the ranking, the
  selection sees all rows; the errors of the maps are cross-validated, the choice of joints is not.
* ``SHM9 … SHM14`` — the Table III presets of Cobos et al. (when the table has the human24 joints).
* ``rules12`` — fixed rules, no fit: DIP = 2/3·PIP on every finger, the middle finger copies the
  index, the little finger copies the ring (12 independent joints); ``rules20`` — DIP = 2/3·PIP only.

Cross-validation (``cv``): ``subject`` (leave one subject out), ``trial`` (leave one trial out),
``block`` (``n_blocks`` contiguous blocks of rows), ``none`` (in-sample), or ``auto`` (subject if
there are ≥ 2 subjects, else trial if ≥ 2 trials, else block).  The errors in the ``shm`` table are
from the fold models on the rows they were not fit on; ``shm_constraints`` holds the maps refit on
all rows (what ``--apply`` uses).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import pandas as pd

from handpipe.schemas import HUMAN24_JOINTS
from handpipe.schemas.errors import HandpipeError

from .batches import Progress, Rows, no_progress, runs
from .ranking import METHODS, rank_joints, ranked_order
from .synergies import Moments
from .synergy_tables import FitTables

MAX_TRIAL_FOLDS = 20  # leave-one-trial-out up to this many trials, grouped k-fold beyond
PIECE = 1024  # rows per product in evaluate: keeps the rows × Σ|D| temporaries in cache
MANDATORY = ("index_pip", "thumb_tmc_aa", "index_mcp_aa")
_SHM9 = ("index_pip", "thumb_tmc_aa", "thumb_tmc_fe", "index_mcp_aa", "middle_pip", "little_pip",
         "ring_pip", "little_mcp_aa", "little_cmc")
TABLE_III: dict[str, tuple[str, ...]] = {"SHM9": _SHM9}
for _k, _j in zip(range(10, 15), ("index_mcp_fe", "thumb_mcp_fe", "middle_mcp_fe", "ring_mcp_fe", "little_mcp_fe")):
    TABLE_III[f"SHM{_k}"] = TABLE_III[f"SHM{_k - 1}"] + (_j,)

FOUR_FAMILIES = "prismatic_precision,prismatic_power,circular_power,circular_precision"


def intended_for(k: int, n: int) -> str:
    """Grasp families a k-DoF SHM is meant for (Cobos et al. §IV A–C)."""
    if k <= 3:
        return "circular_power"
    if k <= 8:  # the paper: 4–6 circular and prismatic power; 7–8 are not discussed, kept with the power class
        return "circular_power,prismatic_power"
    if k <= 14:
        return FOUR_FAMILIES
    return FOUR_FAMILIES + ",heavy_power"


@dataclass
class ShmModel:
    name: str
    k: int
    independent: list[str]
    selection: str  # ranking | greedy | cobos_table_iii | rules
    # fixed rules: dependent joint -> {independent joint: coefficient}
    rules: dict[str, dict[str, float]] | None = None


def rule_models(joints: Sequence[str]) -> list[ShmModel]:
    """The fixed-rule models (human24 names only)."""
    js = set(joints)
    fingers = ("index", "middle", "ring", "little")
    if not all(f"{f}_{p}" in js for f in fingers for p in ("cmc", "mcp_aa", "mcp_fe", "pip", "dip")):
        return []
    out = []
    dip = {f"{f}_dip": {f"{f}_pip": 2.0 / 3.0} for f in fingers}
    out.append(ShmModel("rules20", len(joints) - 4, [j for j in joints if j not in dip], "rules", dip))
    r: dict[str, dict[str, float]] = {}
    for f, src in (("index", "index"), ("middle", "index"), ("ring", "ring"), ("little", "ring")):
        r[f"{f}_dip"] = {f"{src}_pip": 2.0 / 3.0}
        if f != src:
            for p in ("cmc", "mcp_aa", "mcp_fe", "pip"):
                r[f"{f}_{p}"] = {f"{src}_{p}": 1.0}
    out.append(ShmModel("rules12", len(joints) - len(r), [j for j in joints if j not in r], "rules", r))
    return out


# --------------------------------------------------------------------------- linear maps
def linear_map(m: Moments, I: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares affine map q_D ≈ A q_I + b from moments (pseudo-inverse: collinear joints are fine)."""
    if len(D) == 0:
        return np.zeros((0, len(I))), np.zeros(0)
    if len(I) == 0:
        return np.zeros((len(D), 0)), m.mean[D].copy()
    S = m.m2
    SII = S[np.ix_(I, I)]
    scale = max(np.trace(SII) / len(I), 1e-300)
    A = S[np.ix_(D, I)] @ np.linalg.pinv(SII, rcond=1e-10, hermitian=True) if scale > 0 else np.zeros((len(D), len(I)))
    b = m.mean[D] - A @ m.mean[I]
    return A, b


def sse_from_moments(m: Moments, I: np.ndarray, D: np.ndarray, A: np.ndarray, b: np.ndarray) -> float:
    """Σ over rows and dependent joints of (q_D − A q_I − b)², exactly, from the held-out moments."""
    if m.n == 0 or len(D) == 0:
        return 0.0
    J = len(m.mean)
    L = np.zeros((len(D), J))
    L[np.arange(len(D)), D] = 1.0
    if len(I):
        L[:, I] -= A
    r = L @ m.mean - b
    return float(max(np.einsum("ij,jk,ik->", L, m.m2, L), 0.0) + m.n * r @ r)


def _greedy(total: Moments, mandatory: list[int], J: int) -> list[int]:
    chosen = list(mandatory)
    rest = [j for j in range(J) if j not in chosen]
    while rest:
        best, best_sse = None, np.inf
        for j in rest:
            I = np.array(chosen + [j])
            D = np.array([d for d in range(J) if d not in I], dtype=int)
            A, b = linear_map(total, I, D)
            s = sse_from_moments(total, I, D, A, b)
            if s < best_sse - 1e-15:
                best, best_sse = j, s
        chosen.append(best)
        rest.remove(best)
    return chosen


# --------------------------------------------------------------------------- grouped moments
@dataclass
class Chunk:
    """Rows of a joint-angle table: ``X`` (n × J, rad) plus per-row labels (None: all the same)."""

    X: np.ndarray
    subject: Any = None
    trial: Any = None
    family: Any = None
    row0: int = 0  # global index of the first row (for block folds and the fingertip sample)


def _codes(values, n: int) -> tuple[np.ndarray, np.ndarray]:
    if values is None:
        return np.zeros(n, dtype=np.int64), np.array([None], dtype=object)
    codes, uniques = pd.factorize(pd.Series(values, copy=False), use_na_sentinel=False)
    return codes.astype(np.int64), np.asarray(uniques, dtype=object)


def group_rows(chunk: Chunk, n_rows: int, n_blocks: int):
    """Sort the chunk's rows by (subject, trial, block, family); yields (key tuple, row indices)."""
    n = len(chunk.X)
    cs, us = _codes(chunk.subject, n)
    ct, ut = _codes(chunk.trial, n)
    cf, uf = _codes(chunk.family, n)
    block = ((chunk.row0 + np.arange(n, dtype=np.int64)) * n_blocks) // max(n_rows, 1)
    combo = ((cs * (len(ut) + 1) + ct) * (n_blocks + 1) + block) * (len(uf) + 1) + cf
    uniq, inv = np.unique(combo, return_inverse=True)
    order = np.argsort(inv, kind="stable")
    bounds = np.searchsorted(inv[order], np.arange(len(uniq) + 1))
    for g in range(len(uniq)):
        idx = order[bounds[g]:bounds[g + 1]]
        i = idx[0]
        yield (_label(us[cs[i]]), _label(ut[ct[i]]), int(block[i]), _label(uf[cf[i]])), idx


def _label(v) -> str | None:
    if v is None or (isinstance(v, float) and np.isnan(v)) or v is pd.NA:
        return None
    return str(v)


class GroupedMoments:
    """Exact moments per (subject, trial, block, family) group, accumulated chunk by chunk."""

    def __init__(self, n_features: int, n_rows: int, n_blocks: int = 5):
        self.J, self.n_rows, self.n_blocks = n_features, n_rows, n_blocks
        self.groups: dict[tuple, Moments] = {}

    def update(self, chunk: Chunk) -> "GroupedMoments":
        X = np.asarray(chunk.X, dtype=np.float64)
        if X.shape[1] != self.J:
            raise HandpipeError(f"expected {self.J} joint columns, found {X.shape[1]}")
        for key, idx in group_rows(Chunk(X, chunk.subject, chunk.trial, chunk.family, chunk.row0), self.n_rows, self.n_blocks):
            m = Moments.of(X[idx])
            self.groups[key] = self.groups[key] + m if key in self.groups else m
        return self

    def total(self, pred: Callable[[tuple], bool] | None = None) -> Moments:
        return Moments.sum((m for k, m in self.groups.items() if pred is None or pred(k)), self.J)


# --------------------------------------------------------------------------- the estimator
class SimplifiedHandModels:
    """Joint ranking + SHM construction, constraint fitting and cross-validated errors.

    Use ``fit(X, subject=…, trial=…, family=…)`` for arrays in memory, or ``fit_grouped(GroupedMoments)``
    then ``evaluate(chunks)`` for streamed data.  Learned: ``ranking_`` (joint_ranking table),
    ``models_`` (list of ShmModel), ``cv_`` (split description), ``table_`` (shm), ``constraints_``,
    ``fingertip_errors_`` (whether ``table_`` has fingertip errors: a hand model with these joints).
    """

    def __init__(self, joint_names: Sequence[str], hand=None, rank_method: str = "cobos",
                 rank_components: int | None = 5, variance_threshold: float | None = None,
                 selection: str = "greedy", cv: str = "auto", n_blocks: int = 5,
                 presets: bool = True, rules: bool = True, max_fingertip_frames: int = 5_000):
        self.joint_names = list(joint_names)
        self.hand = hand
        self.rank_method = rank_method
        self.rank_components = rank_components
        self.variance_threshold = variance_threshold
        self.selection = selection
        self.cv = cv
        self.n_blocks = n_blocks
        self.presets = presets
        self.rules = rules
        self.max_fingertip_frames = max_fingertip_frames

    # -- in memory ------------------------------------------------------------
    def fit(self, X, subject=None, trial=None, family=None) -> "SimplifiedHandModels":
        X = np.asarray(X, dtype=np.float64)
        gm = GroupedMoments(X.shape[1], len(X), self.n_blocks).update(Chunk(X, subject, trial, family, 0))
        self.fit_grouped(gm)
        return self.evaluate(lambda: iter([Chunk(X, subject, trial, family, 0)]))

    # -- pass 1: moments -> ranking, models, maps, exact RMS --------------------
    def fit_grouped(self, gm: GroupedMoments) -> "SimplifiedHandModels":
        J = len(self.joint_names)
        if gm.J != J:
            raise HandpipeError(f"expected moments over {J} joints, found {gm.J}")
        total = gm.total()
        if total.n < 3:
            raise HandpipeError(f"expected at least 3 frames to build simplified hand models, found {total.n}")
        self.n_rows_ = total.n
        self.ranking_ = rank_joints(total.cov, self.joint_names, self.rank_components, self.variance_threshold)
        self.models_ = self._build_models(total)
        self._folds(gm)
        fam_keys = sorted({k[3] for k in gm.groups}, key=lambda v: (v is None, v or ""))
        self.families_ = fam_keys
        # per model: SSE per family (exact), n per family
        idx = {j: i for i, j in enumerate(self.joint_names)}
        self.fold_maps_: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        self.sse_ = {}
        fam_n = {f: 0 for f in fam_keys}
        for key, m in gm.groups.items():
            fam_n[key[3]] += m.n
        self.family_n_ = fam_n
        # moments per (fold, family): SSE is additive over rows, so these are all the held-out errors need
        ff: dict[tuple[int, Any], Moments] = {}
        for key, m in gm.groups.items():
            k2 = (self._fold_of(key), key[3])
            ff[k2] = ff[k2] + m if k2 in ff else m
        fold_totals = [Moments.sum((m for (f2, _), m in ff.items() if f2 == f), J) for f in range(self.n_folds_)]
        for model in self.models_:
            I, D = self._split(model, idx)
            maps = []
            sse = {f: 0.0 for f in fam_keys}
            for f in range(self.n_folds_):
                train = total - fold_totals[f] if self.cv_mode_ != "none" else total
                if model.rules is not None:
                    A, b = self._rule_map(model, I, D)
                else:
                    if train.n < 2:
                        raise HandpipeError(f"cross-validation fold {f} leaves {train.n} training rows; use cv=none or more data", param="cv")
                    A, b = linear_map(train, I, D)
                maps.append((A, b))
                for (f2, fam), m in ff.items():
                    if f2 == f:
                        sse[fam] += sse_from_moments(m, I, D, A, b)
            self.fold_maps_[model.name] = maps
            self.sse_[model.name] = sse
        # final maps on all rows
        self.maps_ = {}
        for model in self.models_:
            I, D = self._split(model, idx)
            self.maps_[model.name] = self._rule_map(model, I, D) if model.rules is not None else linear_map(total, I, D)
        self.constraints_ = self._constraints_table()
        return self

    def _build_models(self, total: Moments) -> list[ShmModel]:
        J = len(self.joint_names)
        idx = {j: i for i, j in enumerate(self.joint_names)}
        mandatory = [j for j in MANDATORY if j in idx]
        if self.selection == "ranking":
            order = ranked_order(self.ranking_, self.rank_method)
            seq = mandatory + [j for j in order if j not in mandatory]
        elif self.selection == "greedy":
            seq = [self.joint_names[i] for i in _greedy(total, [idx[j] for j in mandatory], J)]
        else:
            raise HandpipeError(f"selection={self.selection!r}: expected 'ranking' or 'greedy'", param="selection")
        self.order_ = seq
        models = [ShmModel(f"k{k}", k, seq[:k], self.selection) for k in range(1, J + 1)]
        if self.presets and all(j in idx for p in TABLE_III.values() for j in p):
            models += [ShmModel(n, len(p), list(p), "cobos_table_iii") for n, p in TABLE_III.items()]
        if self.rules:
            models += rule_models(self.joint_names)
        return models

    def _split(self, model: ShmModel, idx: dict[str, int]) -> tuple[np.ndarray, np.ndarray]:
        I = np.array([idx[j] for j in model.independent], dtype=int)
        D = np.array([i for i in range(len(self.joint_names)) if i not in set(I.tolist())], dtype=int)
        return I, D

    def _rule_map(self, model: ShmModel, I: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = {self.joint_names[i]: p for p, i in enumerate(I)}
        A = np.zeros((len(D), len(I)))
        for r, d in enumerate(D):
            for src, c in model.rules[self.joint_names[d]].items():
                A[r, pos[src]] = c
        return A, np.zeros(len(D))

    def _folds(self, gm: GroupedMoments) -> None:
        subjects = sorted({k[0] for k in gm.groups}, key=str)
        trials = sorted({(k[0], k[1]) for k in gm.groups}, key=str)
        mode = self.cv
        if mode == "auto":
            mode = "subject" if len(subjects) >= 2 else ("trial" if len(trials) >= 2 else "block")
        if mode == "subject":
            if len(subjects) < 2:
                raise HandpipeError(f"cv=subject: expected at least 2 subjects, found {len(subjects)}; use cv=trial or cv=block", param="cv")
            units = subjects
            self._unit = lambda k: k[0]
            desc = f"leave-one-subject-out ({len(units)} folds)"
        elif mode == "trial":
            if len(trials) < 2:
                raise HandpipeError(f"cv=trial: expected at least 2 trials, found {len(trials)}; use cv=block", param="cv")
            if len(trials) <= MAX_TRIAL_FOLDS:
                units = trials
                self._unit = lambda k: (k[0], k[1])
                desc = f"leave-one-trial-out ({len(units)} folds{', one subject' if len(subjects) == 1 else ''})"
            else:  # many trials: grouped k-fold, trial i (sorted) in fold i mod MAX_TRIAL_FOLDS
                tf = {t: i % MAX_TRIAL_FOLDS for i, t in enumerate(trials)}
                units = list(range(MAX_TRIAL_FOLDS))
                self._unit = lambda k: tf[(k[0], k[1])]
                desc = (f"{MAX_TRIAL_FOLDS}-fold by trial (whole trials held out; {len(trials)} trials"
                        f"{', one subject' if len(subjects) == 1 else ''})")
        elif mode == "block":
            units = sorted({k[2] for k in gm.groups})
            self._unit = lambda k: k[2]
            desc = f"{len(units)} contiguous blocks of rows, leave-one-block-out (one subject, one trial)"
        elif mode == "none":
            units = [0]
            self._unit = lambda k: 0
            desc = "none: errors are in-sample (fit and measured on the same rows)"
        else:
            raise HandpipeError(f"cv={self.cv!r}: expected auto, subject, trial, block or none", param="cv")
        self.cv_mode_ = mode
        self._fold_index = {u: i for i, u in enumerate(units)}
        self.n_folds_ = len(units)
        self.cv_ = desc

    def _fold_of(self, key: tuple) -> int:
        return self._fold_index[self._unit(key)]

    # -- pass 2: max errors, fingertip errors -----------------------------------
    def evaluate(self, chunks: Callable[[], Iterable[Chunk]]) -> "SimplifiedHandModels":
        """Max joint error over all rows and fingertip errors on an evenly spaced sample (``max_fingertip_frames``)."""
        from threadpoolctl import threadpool_limits

        # the products here are small (PIECE rows): BLAS threads only add start-up and spin-wait cost
        with threadpool_limits(1, user_api="blas"):
            return self._evaluate(chunks)

    def _evaluate(self, chunks: Callable[[], Iterable[Chunk]]) -> "SimplifiedHandModels":
        J = len(self.joint_names)
        idx = {j: i for i, j in enumerate(self.joint_names)}
        fam_pos = {f: i for i, f in enumerate(self.families_)}
        nm, nf = len(self.models_), len(self.families_)
        self.max_err_ = np.zeros((nm, nf))
        tip_sq = np.zeros((nm, nf))
        tip_max = np.zeros((nm, nf))
        tip_n = np.zeros(nf, dtype=np.int64)
        fk = self._fk()
        stride = max(1, -(-self.n_rows_ // self.max_fingertip_frames)) if fk is not None and self.max_fingertip_frames else 0
        splits = [self._split(m, idx) for m in self.models_]
        # all models' predictions in one product per fold: q_D(all models) = X @ W_f + c_f, where the columns of
        # model m are its dependent joints (W_f[I_m, cols_m] = A_mᵀ); one GEMM instead of one small product per model
        with_dep = [mi for mi, (_, D) in enumerate(splits) if len(D)]
        dcols = np.concatenate([splits[mi][1] for mi in with_dep]) if with_dep else np.zeros(0, dtype=int)
        seg = np.cumsum([0] + [len(splits[mi][1]) for mi in with_dep])[:-1]
        W = np.zeros((self.n_folds_, J, len(dcols)))
        cvec = np.zeros((self.n_folds_, len(dcols)))
        for f in range(self.n_folds_):
            for s0, mi in zip(seg, with_dep):
                I, D = splits[mi]
                A, bb = self.fold_maps_[self.models_[mi].name][f]
                W[f][np.ix_(I, np.arange(s0, s0 + len(D)))] = A.T
                cvec[f, s0:s0 + len(D)] = bb
        buf, gbuf = np.empty((PIECE, len(dcols))), np.empty((PIECE, len(dcols)))
        samples: list[tuple[np.ndarray, int, int]] = []  # (rows, fold, family) kept for one batched FK per model
        for chunk in chunks():
            X = np.asarray(chunk.X, dtype=np.float64)
            n = len(X)
            fold_r = np.zeros(n, dtype=np.int64)
            fam_r = np.zeros(n, dtype=np.int64)
            for key, rows in group_rows(Chunk(X, chunk.subject, chunk.trial, chunk.family, chunk.row0), self.n_rows_, self.n_blocks):
                fold_r[rows] = self._fold_of(key) if self.cv_mode_ != "none" else 0
                fam_r[rows] = fam_pos[key[3]]
            # one block of rows per fold (sorted by family inside): few large products instead of one per group
            order = np.lexsort((fam_r, fold_r))
            Xo, fo, fa = X[order], fold_r[order], fam_r[order]
            cuts = np.flatnonzero(np.diff(fo)) + 1
            starts, ends = np.r_[0, cuts], np.r_[cuts, n]
            # split fold blocks into pieces of ≤ PIECE rows: the temporaries of each product then stay in cache
            pieces = [(int(x), int(min(x + PIECE, e))) for a0, e in zip(starts, ends) for x in range(int(a0), int(e), PIECE)]
            for a, b in pieces:
                f = int(fo[a])
                Xg, fg = Xo[a:b], fa[a:b]
                cb = np.r_[0, np.flatnonzero(np.diff(fg)) + 1]
                cfam = fg[cb]
                if stride:
                    pos = chunk.row0 + order[a:b]
                    sel = np.flatnonzero(pos % stride == 0)
                    for c in np.unique(fg[sel]):
                        samples.append((Xg[sel[fg[sel] == c]], f, int(c)))
                if with_dep:
                    E = np.matmul(Xg, W[f], out=buf[: len(Xg)])                      # rows × Σ|D_m|, in place
                    E += cvec[f]
                    np.subtract(np.take(Xg, dcols, axis=1, out=gbuf[: len(Xg)]), E, out=E)
                    np.abs(E, out=E)
                    rowmax = np.maximum.reduceat(E, seg, axis=1)                      # rows × models
                    fmax = np.maximum.reduceat(rowmax, cb, axis=0)                    # families × models
                    self.max_err_[np.ix_(with_dep, cfam)] = np.maximum(self.max_err_[np.ix_(with_dep, cfam)], fmax.T)
        if samples:
            Xs = np.vstack([x for x, _, _ in samples])
            fold = np.concatenate([np.full(len(x), f) for x, f, _ in samples])
            fam = np.concatenate([np.full(len(x), c) for x, _, c in samples])
            tip_n[:] = np.bincount(fam, minlength=nf)
            tips0 = fk(Xs)
            for mi, (model, (I, D)) in enumerate(zip(self.models_, splits)):
                if len(D) == 0:
                    continue
                Xr = Xs.copy()
                for f in np.unique(fold):
                    sel = fold == f
                    A, b = self.fold_maps_[model.name][f]
                    Xr[np.ix_(sel, D)] = Xs[sel][:, I] @ A.T + b
                d = np.linalg.norm(fk(Xr) - tips0, axis=-1).reshape(len(Xs), -1)  # frames × fingers
                tip_sq[mi] = np.bincount(fam, weights=(d ** 2).sum(axis=1), minlength=nf)
                np.maximum.at(tip_max[mi], fam, d.max(axis=1))
        self._tip = (tip_sq, tip_max, tip_n, fk is not None)
        self.fingertip_errors_ = fk is not None  # whether table_ holds FK fingertip errors
        self.table_ = self._shm_table()
        return self

    def _fk(self):
        """Fingertip positions (frames × fingers × 3, m) from rows in our joint order, or None without a hand model."""
        hand = self.hand
        if hand is None:
            return None
        names = list(hand.joint_names)
        if set(names) != set(self.joint_names):
            return None
        perm = np.array([self.joint_names.index(j) for j in names])
        return lambda X: np.asarray(hand.fingertips(X[:, perm]))

    def _shm_table(self) -> pd.DataFrame:
        J = len(self.joint_names)
        tip_sq, tip_max, tip_n, has_fk = self._tip
        n_fingers = len(getattr(self.hand, "fingers", ())) or 1
        human24 = set(self.joint_names) == set(HUMAN24_JOINTS)
        rows = []
        for mi, m in enumerate(self.models_):
            n_dep = J - m.k
            scopes = [("all", list(range(len(self.families_))))] + [
                (f if f is not None else "unlabelled", [i]) for i, f in enumerate(self.families_)]
            if len(self.families_) == 1:
                scopes = scopes[:1]
            for scope, fams in scopes:
                n = sum(self.family_n_[self.families_[i]] for i in fams)
                sse = sum(self.sse_[m.name][self.families_[i]] for i in fams)
                tn = int(tip_n[fams].sum())
                rows.append({
                    "model": m.name, "k": m.k, "selection": m.selection,
                    "independent": ",".join(m.independent),
                    "dependent": ",".join(j for j in self.joint_names if j not in set(m.independent)),
                    "intended_for": intended_for(m.k, J) if human24 else "n/a (the paper's classes are for the 24-DoF human model)",
                    "scope": scope, "n_frames": n,
                    "rms_joint_error": np.sqrt(sse / (n * J)) if n else np.nan,
                    "rms_dependent_error": np.sqrt(sse / (n * n_dep)) if n and n_dep else 0.0,
                    "max_joint_error": float(self.max_err_[mi, fams].max()),
                    "rms_fingertip_error": np.sqrt(tip_sq[mi, fams].sum() / (tn * n_fingers)) if has_fk and tn else np.nan,
                    "max_fingertip_error": float(tip_max[mi, fams].max()) if has_fk and tn else np.nan,
                    "n_fingertip_frames": tn,
                    "cv": self.cv_,
                })
        return pd.DataFrame(rows)

    def _constraints_table(self) -> pd.DataFrame:
        idx = {j: i for i, j in enumerate(self.joint_names)}
        recs: list[tuple] = []
        for m in self.models_:
            I, D = self._split(m, idx)
            A, b = self.maps_[m.name]
            kind = "rule" if m.rules is not None else "linear"
            for j in m.independent:
                recs.append((m.name, m.k, j, j, 1.0, "independent"))
            for r, d in enumerate(D):
                dn = self.joint_names[d]
                for c, i in enumerate(I):
                    if kind == "rule" and A[r, c] == 0:
                        continue
                    recs.append((m.name, m.k, dn, self.joint_names[i], float(A[r, c]), kind))
                recs.append((m.name, m.k, dn, "offset", float(b[r]), kind))
        return pd.DataFrame(recs, columns=["model", "k", "joint", "term", "coefficient", "kind"])


# --------------------------------------------------------------------------- applying a model
def model_from_constraints(constraints: pd.DataFrame, model: str) -> tuple[list[str], list[str], np.ndarray, np.ndarray]:
    """(independent joints, dependent joints, A, b) of one model of an ``shm_constraints`` table."""
    t = constraints[constraints["model"] == model]
    if t.empty:
        known = ", ".join(dict.fromkeys(constraints["model"]))
        raise HandpipeError(f"shm_constraints: expected a model named {model!r}, found only {known}")
    indep = list(t.loc[t["kind"] == "independent", "joint"])
    dep_rows = t[t["kind"] != "independent"]
    dep = list(dict.fromkeys(dep_rows["joint"]))
    A = np.zeros((len(dep), len(indep)))
    b = np.zeros(len(dep))
    ri = {j: i for i, j in enumerate(dep)}
    ci = {j: i for i, j in enumerate(indep)}
    for j, term, c in zip(dep_rows["joint"], dep_rows["term"], dep_rows["coefficient"]):
        if term == "offset":
            b[ri[j]] = c
        else:
            A[ri[j], ci[term]] = c
    return indep, dep, A, b


def apply_model(constraints: pd.DataFrame, model: str, df: pd.DataFrame, source: str = "input") -> tuple[pd.DataFrame, list[str]]:
    """Reconstruct every joint of ``df`` from the model's independent joints; returns (df, dependent joints)."""
    indep, dep, A, b = model_from_constraints(constraints, model)
    missing = [j for j in indep if j not in df.columns]
    if missing:
        raise HandpipeError(f"{source}: expected the independent joints of {model} ({', '.join(indep)}), "
                            f"found no column(s) {', '.join(missing)}")
    X = df[indep].to_numpy(dtype=np.float64)
    out = df.copy()
    Y = X @ A.T + b
    for i, j in enumerate(dep):
        out[j] = Y[:, i]
    return out, dep


# --------------------------------------------------------------------------- streamed fit of the tables
SELECTIONS = ("greedy", "ranking")
CV_MODES = ("auto", "subject", "trial", "block", "none")


def check_shm_options(joints: Sequence[str], columns: Sequence[str], label: str, *, family_column: str | None = None,
                      rank_components: int | None = 5, variance_threshold: float | None = None, rank_method: str = "cobos",
                      selection: str = "greedy", cv: str = "auto") -> None:
    """The options of ``fit_shm_tables`` checked against the table before any row is read (one-line errors naming
    the parameter): the ranking method, joint selection and cv mode, the family column, the ranking components."""
    if rank_method not in METHODS:
        raise HandpipeError(f"rank_method={rank_method!r}: expected one of {', '.join(METHODS)}", param="rank_method")
    if selection not in SELECTIONS:
        raise HandpipeError(f"selection={selection!r}: expected one of {', '.join(SELECTIONS)}", param="selection")
    if cv not in CV_MODES:
        raise HandpipeError(f"cv={cv!r}: expected one of {', '.join(CV_MODES)}", param="cv")
    if family_column and family_column not in columns:
        raise HandpipeError(f"family_column={family_column}: expected a column of {label}, found columns "
                            f"{', '.join(list(columns)[:40])}", param="family_column")
    if variance_threshold is None and rank_components is not None and rank_components > len(joints):
        raise HandpipeError(f"rank_components={rank_components}: expected at most {len(joints)} (the number of joints)",
                            param="rank_components")


def check_shm_rows(n: int, J: int, label: str, rank_components: int | None, variance_threshold: float | None) -> list[str]:
    """An error when ``n`` usable rows are too few for the ranking's components (a PCA of n rows has at most n - 1
    with variance); the warnings when they are fewer than the joints (rank-deficient: models beyond n - 1
    independent joints are not determined by the data)."""
    m = rank_components if variance_threshold is None else None
    if n < 3 or (m is not None and n <= m):
        need = max(3, (m or 0) + 1)
        raise HandpipeError(f"{label}: expected at least {need} usable rows to build simplified hand models"
                            + (f" with rank_components={m}" if m is not None and m + 1 >= 3 else "")
                            + f" (a PCA of n rows has at most n - 1 components), found {n}", param="rank_components")
    if n < J:
        return [f"{label}: {n} usable rows for {J} joints: the PCA is rank-deficient and models with more than "
                f"{n - 1} independent joints are not determined by the data"]
    return []


def fit_shm_tables(rows: Rows, joints: list[str], *, columns: list[str], n_rows: int, label: str, hand=None,
                   family_column: str | None = None, rank_components: int = 5, variance_threshold: float | None = None,
                   rank_method: str = "cobos", selection: str = "greedy", cv: str = "auto", fingertip_frames: int = 5_000,
                   progress: Progress = no_progress):
    """The joint_ranking, shm and shm_constraints tables of the joint-angle rows ``rows`` (two streamed passes:
    grouped moments, then held-out errors)."""
    check_shm_options(joints, columns, label, family_column=family_column, rank_components=rank_components,
                      variance_threshold=variance_threshold, rank_method=rank_method, selection=selection, cv=cv)
    id_cols = [c for c in ("subject", "trial") if c in columns]
    if family_column:
        id_cols.append(family_column)
    counter: dict[str, int] = {}

    def chunks():
        for b in rows(id_cols, counter):
            if not len(b.X):
                continue
            sub = b.ids["subject"].to_numpy(dtype=object) if "subject" in b.ids else None
            tri = b.ids["trial"].to_numpy(dtype=object) if "trial" in b.ids else None
            fam = b.ids[family_column].to_numpy(dtype=object) if family_column else None
            # positions must be contiguous for block folds: kept rows take their original positions
            if b.pos is not None:
                for lo in runs(b.pos):
                    yield Chunk(b.X[lo[0]:lo[1]], _sl(sub, lo), _sl(tri, lo), _sl(fam, lo), b.row0 + int(b.pos[lo[0]]))
            else:
                yield Chunk(b.X, sub, tri, fam, b.row0)

    model = SimplifiedHandModels(joints, hand=hand, rank_method=rank_method, rank_components=rank_components,
                                 variance_threshold=variance_threshold, selection=selection, cv=cv,
                                 max_fingertip_frames=fingertip_frames)
    gm = GroupedMoments(len(joints), n_rows, model.n_blocks)
    with progress("shm: moments", n_rows) as bar:
        for ch in chunks():
            gm.update(ch)
            bar.advance(len(ch.X))
    n_used, n_bad = counter.get("rows", 0), counter.get("nonfinite", 0)
    warnings = check_shm_rows(gm.total().n, len(joints), label, rank_components, variance_threshold)
    model.fit_grouped(gm)
    with progress("shm: held-out errors", n_rows) as bar:
        def counted():
            for ch in chunks():
                yield ch
                bar.advance(len(ch.X))
        model.evaluate(counted)
    summary = {"frames_used": n_used, "nonfinite_rows_skipped": n_bad,
               "cv": model.cv_, "ranking_components": int(model.ranking_["n_components"].iloc[0]),
               "fingertip_errors": "FK of hand model " + hand.name if model.fingertip_errors_ else "none (no hand model with these joints)",
               "warnings": warnings}
    meta = {"joints": joints, "source": label, "cv": model.cv_, "selection": selection, "rank_method": rank_method,
            "order": model.order_, "hand": getattr(hand, "name", None)}
    return FitTables(tables={"joint_ranking": model.ranking_, "shm": model.table_, "shm_constraints": model.constraints_},
                     metadata={"shm": meta, "shm_constraints": meta, "joint_ranking": meta}, summary=summary)


def _sl(a, r):
    return None if a is None else a[r[0]:r[1]]
