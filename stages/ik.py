"""The IK solver of retargeting: closed-loop inverse kinematics, batched over frames (Ficuciello et al.).

``solve_tasks`` is the solver of every objective (position, vector, DexPilot: robot vectors that should equal
target vectors, Huber-weighted), with the step regulariser that couples neighbouring frames of a sequence
(block-tridiagonal Levenberg–Marquardt, one banded Cholesky per chunk and iteration).  ``solve_ik`` /
``solve_sequence`` below are the per-frame fingertip-position solves that start it (and the whole solve for
rows without a sequence).

Solvers (per group of fingers that share joint variables, so e.g. every human24 or
DEXMART finger is solved on its own, the two DexCo fingers together):

* ``dls`` (default): damped least squares / Levenberg–Marquardt,
  Δq = Jᵀ(JJᵀ + μI)⁻¹e with a per-frame damping μ that shrinks after a successful
  step and grows after a failed one; joint limits by projection plus an active
  set (a joint sitting on a limit and pushed outwards drops out of the step).
* ``clik``: Jacobian-transpose CLIK as in Ficuciello et al., q ← q + Δt·Jᵀ·K·e,
  with K = I and Δt chosen per frame and iteration as the step that minimises the
  error along Jᵀe (Buss & Kim) times ``gain`` — the fixed-gain version needs a
  hand-tuned Δt per robot size; this one does not.

Couplings are honoured exactly: the solvers work on the independent variables and
the Jacobian columns of coupled chain joints are summed by the chain rule.

Warm start: within one trial frames are solved coarse-to-fine — the first frame
cold, every 256th frame from the 256th frame before it, then frames at stride 128, 64,
32, …, 1, each started from the solution of the frame ``stride`` rows before it in
the same trial — so every frame starts from an earlier, nearby solution on the same
branch (the last level is the previous frame) while each level is one batched
solve across all trials.  Frames that end above the tolerance are retried from
the nearest workspace samples, then random in-limit starts (drawn from a hash of the frame's own
targets, so a frame's result does not depend on the other frames of its batch) and keep the best pose; an unreachable target ends at the
closest pose found and is flagged ``reached = False``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Callable, Mapping, Sequence

import numpy as np

from handpipe.schemas import arrays

from .handmodel import Chain, HandModel, lin

COARSE_STRIDE = 256
CHUNK = 32
# the warm-start levels of a sequence when the coupled, step-regularised solve follows (solve_sequence's ``chunk``,
# ``coarse_stride``): that solve joins up the postures across chunk starts, so short chunks and a long coarse stride
# do (fewer sequential batches: 1 + N/1024 + 7 + 7 instead of 1 + N/256 + 3 + 31); on bench/bench_retarget.py's
# 10,000-frame position sequences the warm starts take 0.29 instead of 0.46 s (Allegro) and 0.26 instead of 0.45 s
# (Shadow), jumps and fingertip errors unchanged (0 / 2, 0.0000 mm); chunks of 4 or a stride of 2048 gain no more
SMOOTHED_CHUNK = 8
SMOOTHED_STRIDE = 1024


@dataclass
class IKResult:
    q: np.ndarray            # (N, n_joints) rad (prismatic: m)
    finger_err: np.ndarray   # (N, F) m, per targeted finger
    residual: np.ndarray     # (N,) m, largest fingertip error
    iterations: np.ndarray   # (N,) solver iterations (summed over finger groups and restarts)
    reached: np.ndarray      # (N,) residual < tolerance
    fingers: tuple[str, ...]


@dataclass(frozen=True)
class _Group:
    fingers: tuple[int, ...]      # indices into the targeted fingers
    chains: tuple[Chain, ...]     # chains with C restricted to ``vars``
    vars: np.ndarray              # independent joint indices moved by these fingers


def _groups(hand: HandModel, fingers: Sequence[str]) -> list[_Group]:
    """Targeted fingers grouped by shared independent joints (union–find over joint sets); cached per model."""
    key = f"groups:{tuple(fingers)}"
    if key not in hand._cache:
        hand._cache[key] = _make_groups(hand, fingers)
    return hand._cache[key]


def _overlap_components(sets: Sequence[set], skip_empty: bool = False) -> list[list[int]]:
    """Indices of ``sets`` grouped so that sets sharing an element (directly or through others) are together
    (union–find), in order of first appearance; with ``skip_empty`` empty sets are left out."""
    parent = list(range(len(sets)))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i
    for i in range(len(sets)):
        for j in range(i + 1, len(sets)):
            if sets[i] & sets[j]:
                parent[find(i)] = find(j)
    comps: dict[int, list[int]] = {}
    for i in range(len(sets)):
        if sets[i] or not skip_empty:
            comps.setdefault(find(i), []).append(i)
    return list(comps.values())


def _make_groups(hand: HandModel, fingers: Sequence[str]) -> list[_Group]:
    chains = [hand.chain(f) for f in fingers]
    sets = [set(c.vars.tolist()) for c in chains]
    out = []
    for members in _overlap_components(sets):
        v = np.array(sorted(set().union(*(sets[i] for i in members))), dtype=int)
        sub = tuple(replace(chains[i], C=chains[i].C[:, v]) for i in members)
        out.append(_Group(tuple(members), sub, v))
    return out


def _fk_jac(hand: HandModel, g: _Group, q: np.ndarray):
    """Stacked tip positions (N, k, 3) and Jacobian (N, 3k, nv) of a group at its variables q (N, nv)."""
    ps, Js = [], []
    for ch in g.chains:
        p, J = hand._chain_fk_jac(ch, q)
        ps.append(p)
        Js.append(J)
    return np.stack(ps, axis=1), np.concatenate(Js, axis=1)


def _fk(hand: HandModel, g: _Group, q: np.ndarray) -> np.ndarray:
    return np.stack([hand._chain_fk(ch, q)[0] for ch in g.chains], axis=1)


SEED_SAMPLES = 8192
# a coupled segment of a sequence (step term on) stops once an accepted step lowers its cost by less than this
# fraction: before, every segment ran all max_iter iterations (the step and absolute-gain tests never held for 512
# frames at once); on the 10,000-frame benchmark (bench/bench_retarget.py) 1e-4 takes Allegro DexPilot's solve
# from 3.11 to 2.62 s and Shadow vector's from 1.59 to 1.48 s at equal or lower objective error, jump counts within
# one, position unchanged; 1e-3 was faster still but above dex-retargeting's error on Allegro DexPilot
STOP_GAIN = 1e-4


class _Seeds:
    """Random in-limit configurations of a finger group (``Q``) and their fingertips (``P``): the nearest samples to
    a target are cold starts that sit in the right basin far more often than a fixed start."""

    # rows × samples above which the KD-tree answers: a numpy distance block costs ~2 ns per row and sample (24 ms
    # for 1,808 rows of 8,194 samples, the tree's build and query 1 ms), so only a few rows (the frames of a
    # warm-started sequence that jumped) take it, and a warm-started sequence builds no tree
    BRUTE_MAX = 1 << 18

    def __init__(self, Q: np.ndarray, P: np.ndarray):
        self.Q, self.P = Q, P
        self._P2 = np.einsum("ij,ij->i", P, P)
        self._tree = None

    def __getstate__(self) -> dict:
        # a hand model (its cache holds its seeds) goes to the --jobs workers pickled; the tree does not pickle and is
        # rebuilt there in ~1 ms when needed
        return {**self.__dict__, "_tree": None}

    def nearest(self, X: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(distances, indices), each (n, k), of the ``k`` samples nearest to each row of ``X`` (n, d), nearest first."""
        k = min(k, len(self.P))
        n = len(X)
        if n * len(self.P) > self.BRUTE_MAX:
            if self._tree is None:
                self._tree = kd_tree()(self.P)
            d, i = self._tree.query(np.ascontiguousarray(X, dtype=self.P.dtype), k=k)
            return d.reshape(n, k), i.reshape(n, k).astype(np.int64)
        idx = np.empty((n, k), dtype=np.int64)
        rows = max(1, (1 << 21) // len(self.P))   # blocks of ~2 M distances (16 MB)
        for a in range(0, n, rows):
            x = X[a:a + rows]
            D = self._P2[None, :] - 2.0 * (x @ self.P.T)   # + |x|², the same for every sample of a row
            if k == 1:
                idx[a:a + rows, 0] = D.argmin(axis=1)
            else:
                part = np.argpartition(D, k - 1, axis=1)[:, :k]
                order = np.argsort(np.take_along_axis(D, part, axis=1), axis=1, kind="stable")
                idx[a:a + rows] = np.take_along_axis(part, order, axis=1)
        # distances straight from the differences (the expanded form above loses digits for near samples)
        dist = np.sqrt(((X[:, None, :] - self.P[idx]) ** 2).sum(axis=2))
        return dist, idx


def kd_tree():
    """pykdtree's ``KDTree`` class (scipy's cKDTree interface: ``KDTree(data).query(x, k)``, the same nearest
    points and distances; tests/test_retarget_objectives.py), its OpenMP runtime loaded with one thread: its
    queries take a few ms here, and a libgomp that has started threads hangs in a forked child that uses it (the
    local ``--jobs`` pool forks).  ``OMP_NUM_THREADS`` is set only while the extension loads (libgomp reads it
    then), so other OpenMP libraries loaded later keep their own setting."""
    import os

    prev = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        from pykdtree.kdtree import KDTree
    finally:
        if prev is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = prev
    return KDTree


def _seed_table(hand: HandModel, g: _Group, seed: int = 12345) -> _Seeds:
    """The group's seed samples (``_Seeds``), made once per hand model."""
    key = f"seed:{tuple(g.vars.tolist())}:{tuple(c.finger for c in g.chains)}"
    if key not in hand._cache:
        lo, hi = hand.lower[g.vars], hand.upper[g.vars]
        rng = np.random.default_rng(seed)
        n = SEED_SAMPLES if len(g.vars) > 1 else 512
        Q = lo + rng.random((n, len(g.vars))) * (hi - lo)
        Q = np.vstack([0.5 * (lo + hi), np.clip(0.0, lo, hi), Q])
        P = _fk(hand, g, Q).reshape(len(Q), -1)
        hand._cache[key] = _Seeds(Q, P)
    return hand._cache[key]


def _dls_step(J: np.ndarray, e: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """Δq = Jᵀ(JJᵀ+μI)⁻¹e, solved in the smaller of the task/joint dimensions."""
    m, n = J.shape[1], J.shape[2]
    if m == 3 and n >= 3:
        return _dls_step3(J, e, mu)
    Jt = np.swapaxes(J, 1, 2)
    if n <= m:
        A = Jt @ J
        A[:, np.arange(n), np.arange(n)] += mu[:, None]
        return np.linalg.solve(A, (Jt @ e[:, :, None]))[:, :, 0]
    A = J @ Jt
    A[:, np.arange(m), np.arange(m)] += mu[:, None]
    return (Jt @ np.linalg.solve(A, e[:, :, None]))[:, :, 0]


def _dls_step3(J: np.ndarray, e: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """``_dls_step`` of one fingertip (J (N, 3, n), n >= 3): the 3 × 3 system JJᵀ + μI solved by its adjugate, on
    columns of N values (np.linalg.solve's per-matrix LAPACK call made it ~0.55 µs of ~1.3 µs per frame and DLS
    iteration; this is ~0.15 µs).  JJᵀ + μI is symmetric positive definite (μ > 0), so no pivoting is needed."""
    x, y, z = J[:, 0], J[:, 1], J[:, 2]                       # (N, n) rows of J
    a = np.einsum("ij,ij->i", x, x) + mu
    b = np.einsum("ij,ij->i", y, y) + mu
    c = np.einsum("ij,ij->i", z, z) + mu
    d, f, g = np.einsum("ij,ij->i", x, y), np.einsum("ij,ij->i", x, z), np.einsum("ij,ij->i", y, z)
    # adjugate of [[a, d, f], [d, b, g], [f, g, c]]
    A0, A1, A2 = b * c - g * g, f * g - d * c, d * g - b * f
    B1, B2, C2 = a * c - f * f, d * f - a * g, a * b - d * d
    e0, e1, e2 = e[:, 0], e[:, 1], e[:, 2]
    inv = 1.0 / (a * A0 + d * A1 + f * A2)
    w0 = (A0 * e0 + A1 * e1 + A2 * e2) * inv
    w1 = (A1 * e0 + B1 * e1 + B2 * e2) * inv
    w2 = (A2 * e0 + B2 * e1 + C2 * e2) * inv
    return x * w0[:, None] + y * w1[:, None] + z * w2[:, None]


def _solve_group(hand: HandModel, g: _Group | Sequence[_Group], targets: np.ndarray, q0: np.ndarray, lo: np.ndarray,
                 hi: np.ndarray, method: str, max_iter: int, stop_tol: float, gain: float,
                 stall_tol: float = 0.0, damping: float = 1e-3,
                 bounds: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Solve one finger group for all frames. targets (N,k,3), q0 (N,nv). Returns q, per-finger error (N,k), iterations.
    ``damping``: the first step's damping, relative to the Jacobian's scale.

    Several groups of the same size at once: ``g`` a list of groups, rows ``bounds[i]:bounds[i + 1]`` group i's,
    ``lo``/``hi`` (N, nv) per row; every row's steps are the ones it would take alone (the same bits)."""
    N, k = targets.shape[:2]
    stacked = isinstance(g, (list, tuple))

    def fk_jac(qv: np.ndarray, rows: np.ndarray):
        if not stacked:
            return _fk_jac(hand, g, qv)
        cut = np.searchsorted(rows, bounds)
        parts = [_fk_jac(hand, gg, qv[cut[i]:cut[i + 1]]) for i, gg in enumerate(g) if cut[i + 1] > cut[i]]
        return np.concatenate([a for a, _ in parts]), np.concatenate([b for _, b in parts])
    q = np.clip(q0, lo, hi)
    p, J = fk_jac(q, np.arange(N))
    e = (targets - p).reshape(N, 3 * k)
    E = np.einsum("ij,ij->i", e, e)
    ferr = np.linalg.norm((targets - p), axis=2)
    iters = np.zeros(N, dtype=np.int64)
    # initial damping relative to the Jacobian scale (m²/rad²): scale-free across hand sizes
    scale = np.einsum("ijk,ijk->i", J, J) / max(1, J.shape[2]) + 1e-12
    mu = damping * scale
    active = np.flatnonzero(ferr.max(axis=1) > stop_tol)
    eps_lim = 1e-12
    for _ in range(max_iter):
        if active.size == 0:
            break
        Ja, ea, qa = J[active], e[active], q[active]
        lo_a, hi_a = (lo[active], hi[active]) if stacked else (lo, hi)
        if method == "dls":
            dq = _dls_step(Ja, ea, mu[active])
            # active set: joints on a limit and pushed outwards leave the step
            out = ((qa <= lo_a + eps_lim) & (dq < 0)) | ((qa >= hi_a - eps_lim) & (dq > 0))
            rows = np.flatnonzero(out.any(axis=1))
            if rows.size:
                Jm = Ja[rows] * (~out[rows])[:, None, :]
                dq2 = _dls_step(Jm, ea[rows], mu[active][rows])
                dq2[out[rows]] = 0.0
                dq[rows] = dq2
        else:  # Jacobian transpose with the error-minimising step length along Jᵀe
            g_ = np.einsum("ijk,ij->ik", Ja, ea)
            Jg = np.einsum("ijk,ik->ij", Ja, g_)
            alpha = np.einsum("ij,ij->i", ea, Jg) / (np.einsum("ij,ij->i", Jg, Jg) + 1e-300)
            dq = gain * alpha[:, None] * g_
        qn = np.clip(qa + dq, lo_a, hi_a)
        pn, Jn = fk_jac(qn, active)
        en = (targets[active] - pn).reshape(active.size, 3 * k)
        En = np.einsum("ij,ij->i", en, en)
        iters[active] += 1
        if method == "dls":
            ok = En < E[active]
            stall = ok & (E[active] - En < stall_tol * E[active])
            acc = active[ok]
            mu[acc] = np.maximum(mu[acc] * 0.2, 1e-12 * scale[acc])
            rej = active[~ok]
            mu[rej] *= 8.0
        else:
            ok = En <= E[active]
            acc = active[ok]
            slow = En > E[active] * (1 - 1e-8)  # linear convergence has stalled
        q[acc], J[acc], e[acc], E[acc] = qn[ok], Jn[ok], en[ok], En[ok]
        ferr[acc] = np.linalg.norm(en[ok].reshape(-1, k, 3), axis=2)
        step = np.max(np.abs(qn - qa), axis=1)
        if method == "dls":
            # done: converged, or damping so large that no step helps any more (a local minimum / unreachable target)
            stalled = (mu[active] > 1e6 * scale[active]) | (ok & (step < 1e-13)) | stall
        else:
            stalled = (step < 1e-13) | slow
        done = (ferr[active].max(axis=1) <= stop_tol) | stalled
        active = active[~done]
    return q, ferr, iters


_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _mix64(z: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser on uint64 arrays (wrapping arithmetic): a well-mixed hash of each value."""
    with np.errstate(over="ignore"):
        z = z + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def _frame_keys(targets: np.ndarray, seed: int) -> np.ndarray:
    """One 64-bit key per frame from its targets' bits (and ``seed``): the random restarts of a frame come from its
    own key, so they are the same whichever other frames share the solve (a piece of a table, the whole table)."""
    bits = np.ascontiguousarray(np.nan_to_num(targets, nan=0.0), dtype=np.float64).reshape(len(targets), -1).view(np.uint64)
    h = np.full(len(targets), np.uint64(seed) & _M64, dtype=np.uint64)
    for j in range(bits.shape[1]):
        h = _mix64(h ^ bits[:, j])
    return h


def _frame_uniform(keys: np.ndarray, r: int, n: int) -> np.ndarray:
    """Uniform [0, 1) numbers (len(keys), n) for restart ``r``, a function of each frame's key only."""
    z = keys[:, None] ^ np.uint64(r * 1000003 + 1) ^ (np.arange(n, dtype=np.uint64)[None, :] << np.uint64(40))
    return (_mix64(_mix64(z)) >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def solve_ik(hand: HandModel, targets: np.ndarray, fingers: Sequence[str], q0: np.ndarray | None = None, *,
             method: str = "dls", tol: float = 1e-3, stop_tol: float = 1e-6, max_iter: int | None = None,
             gain: float = 1.0, restarts: int = 12, seed: int = 0, stall_tol: float = 0.0) -> IKResult:
    """Joint angles whose fingertips reach ``targets`` (N, F, 3) m for ``fingers`` (robot finger names).

    ``q0`` (N, n) or (n,) is the start (default: the middle of the joint ranges); joints that move no
    targeted finger keep their start value (clipped into the limits).  ``stall_tol`` > 0 (DLS): a frame also stops
    when an accepted step improved its squared error by less than that fraction (for starts of another solve)."""
    if method not in ("dls", "clik"):
        raise ValueError(f"method must be 'dls' or 'clik', found {method!r}")
    targets = np.asarray(targets, float)
    N = targets.shape[0]
    if targets.shape[1:] != (len(fingers), 3):
        raise ValueError(f"targets: expected shape (N, {len(fingers)}, 3), found {targets.shape}")
    max_iter = max_iter or (200 if method == "dls" else 2000)
    if method == "clik":
        restarts = min(restarts, 2)  # each CLIK solve costs ~100x a DLS solve
    cold = q0 is None
    if cold:
        q = np.broadcast_to(hand.mid(), (N, hand.n_joints)).copy()
    else:
        q = np.array(np.broadcast_to(q0, (N, hand.n_joints)), float)
    q = np.clip(q, hand.lower, hand.upper)
    ferr = np.zeros((N, len(fingers)))
    iters = np.zeros(N, dtype=np.int64)
    n_near = max(1, restarts // 2 + 1)
    prep = []
    for g in _groups(hand, fingers):
        lo, hi = hand.lower[g.vars], hand.upper[g.vars]
        fcols = list(g.fingers)
        # frames with a missing target (NaN) for a finger of this group leave it unsolved (error NaN)
        valid = np.flatnonzero(np.isfinite(targets[:, fcols]).all(axis=(1, 2)))
        ferr[:, fcols] = np.nan
        if not valid.size:
            continue
        tg = targets[valid][:, fcols]
        n = valid.size
        seeds = _seed_table(hand, g)
        Q = seeds.Q
        if cold:
            near = seeds.nearest(tg.reshape(n, -1), n_near)[1]
            start = Q[near[:, 0]]
        else:
            # a warm start that is farther from the target than the nearest workspace sample (a jump in the
            # sequence) is replaced by that sample
            warm = q[np.ix_(valid, g.vars)]
            dw = np.linalg.norm((_fk(hand, g, warm) - tg).reshape(n, -1), axis=1)
            # (only for a clear jump: a nearby warm start keeps the solver on the branch of the previous frame; so
            # only frames that moved more than 1 cm need their nearest sample)
            far = np.flatnonzero(dw > 0.01)
            start = warm
            near = np.full((n, min(n_near, len(Q))), -1, dtype=np.int64)   # filled where a restart needs it
            if far.size:
                dist, near[far] = seeds.nearest(tg[far].reshape(far.size, -1), n_near)
                jump = far[dw[far] > 4 * dist[:, 0]]
                start = warm.copy()
                start[jump] = Q[near[jump, 0]]
        prep.append({"g": g, "lo": lo, "hi": hi, "fcols": fcols, "valid": valid, "tg": tg, "seeds": seeds,
                     "near": near, "start": start})
    # the first solve of every group: groups of the same size (joints, fingers: a hand's like fingers) stacked into
    # one batched solve, one loop of iterations for all of them (10,000 Allegro frames in-process: position
    # 1.14 -> 1.09 s, DexPilot 2.38 -> 2.31 s, single runs); each row takes the steps it would take alone
    buckets: dict[tuple[int, int], list[dict]] = {}
    for pp in prep:
        buckets.setdefault((len(pp["g"].vars), len(pp["g"].fingers)), []).append(pp)
    for ps in buckets.values():
        if len(ps) == 1:
            pp = ps[0]
            pp["qg"], pp["fe"], pp["it"] = _solve_group(hand, pp["g"], pp["tg"], pp["start"], pp["lo"], pp["hi"], method,
                                                        max_iter, stop_tol, gain, stall_tol)
            continue
        bounds = np.cumsum([0] + [pp["valid"].size for pp in ps])
        per_row = [np.repeat(np.stack([pp[k] for pp in ps]), np.diff(bounds), axis=0) for k in ("lo", "hi")]
        qg, fe, it = _solve_group(hand, [pp["g"] for pp in ps], np.concatenate([pp["tg"] for pp in ps]),
                                  np.concatenate([pp["start"] for pp in ps]), per_row[0], per_row[1], method, max_iter,
                                  stop_tol, gain, stall_tol, bounds=bounds)
        for pp, a, b in zip(ps, bounds[:-1], bounds[1:]):
            pp["qg"], pp["fe"], pp["it"] = qg[a:b], fe[a:b], it[a:b]
    for pp in prep:
        g, lo, hi, valid, tg, near = pp["g"], pp["lo"], pp["hi"], pp["valid"], pp["tg"], pp["near"]
        Q = pp["seeds"].Q
        qg, fe = pp["qg"].copy(), pp["fe"].copy()
        iters[valid] += pp["it"]
        keys = None
        # frames that stopped above the convergence threshold sit in a local minimum (often on a joint limit) or
        # have an unreachable target: retry them from random in-limit starts and keep the best pose.  A frame
        # leaves the retry set when it converges or after 5 (error under tol) or 2 (error above) restarts in a row
        # that did not improve it (an unreachable target lands in the same closest pose again and again).
        retry = max(10 * stop_tol, 1e-5)
        bad = np.flatnonzero(fe.max(axis=1) > retry)
        stale = np.zeros(bad.size, dtype=np.int64)
        todo = bad[near[bad, 0] < 0] if restarts and bad.size else bad[:0]
        if todo.size:   # warm-started frames to retry: their nearest samples
            near[todo] = pp["seeds"].nearest(tg[todo].reshape(todo.size, -1), near.shape[1])[1]
        for r in range(restarts if bad.size else 0):
            # first the next-nearest seed samples, then uniform random starts
            col = r + (1 if cold else 0)
            if col < near.shape[1]:
                starts = Q[near[bad, col]]
            else:
                keys = _frame_keys(tg, seed) if keys is None else keys
                starts = lo + _frame_uniform(keys[bad], r, len(g.vars)) * (hi - lo)
            qr, fr, itr = _solve_group(hand, g, tg[bad], starts, lo, hi, method, max_iter, stop_tol, gain)
            iters[valid[bad]] += itr
            old = fe[bad].max(axis=1)
            better = fr.max(axis=1) < old * (1 - 1e-3) - 1e-9
            qg[bad[better]], fe[bad[better]] = qr[better], fr[better]
            stale = np.where(better, 0, stale + 1)
            best = fe[bad].max(axis=1)
            # near-converged frames (stuck on a limit) get 5 tries without progress, far ones (likely out of reach) 2
            keep = (best > retry) & (stale < np.where(best < tol, 5, 2))
            bad, stale = bad[keep], stale[keep]
            if not bad.size:
                break
        q[np.ix_(valid, g.vars)] = qg
        ferr[np.ix_(valid, pp["fcols"])] = fe
    res = _max_err(ferr)
    return IKResult(q, ferr, res, iters, np.nan_to_num(res, nan=np.inf) < tol, tuple(fingers))


def polish_tips(hand: HandModel, targets: np.ndarray, fingers: Sequence[str], q: np.ndarray, *, max_iter: int = 30,
                stop_tol: float = 1e-9, damping: float = 1e-2) -> IKResult:
    """Joint angles q (N, n) moved onto fingertip ``targets`` (N, F, 3) by damped least-squares steps from q itself
    (no restarts, no seeds): a solution that is close already becomes exact and, on a redundant finger, keeps its
    null-space posture (the steps are minimum-norm, the first one damped by ``damping`` × the Jacobian's scale:
    1e-2, not 1e-3 as a solve from afar, keeps the Shadow thumb on the coupled solve's path; bench/bench_retarget.py).
    Frames with a missing target for a finger of a group keep that group's joints."""
    targets = np.asarray(targets, float)
    q = np.clip(np.array(q, float), hand.lower, hand.upper)
    N = len(q)
    ferr = np.full((N, len(fingers)), np.nan)
    iters = np.zeros(N, dtype=np.int64)
    for g in _groups(hand, fingers):
        fcols = list(g.fingers)
        valid = np.flatnonzero(np.isfinite(targets[:, fcols]).all(axis=(1, 2)))
        if not valid.size:
            continue
        qg, fe, it = _solve_group(hand, g, targets[valid][:, fcols], q[np.ix_(valid, g.vars)], hand.lower[g.vars],
                                  hand.upper[g.vars], "dls", max_iter, stop_tol, 1.0, damping=damping)
        q[np.ix_(valid, g.vars)] = qg
        ferr[np.ix_(valid, fcols)] = fe
        iters[valid] += it
    res = _max_err(ferr)
    return IKResult(q, ferr, res, iters, np.nan_to_num(res, nan=np.inf) < stop_tol, tuple(fingers))


def _max_err(ferr: np.ndarray) -> np.ndarray:
    """Largest finger error per frame, NaN where no finger had a target."""
    res = np.full(ferr.shape[0], np.nan)
    ok = np.isfinite(ferr).any(axis=1) if ferr.shape[1] else np.zeros(ferr.shape[0], bool)
    if ok.any():
        res[ok] = np.nanmax(ferr[ok], axis=1)
    return res


def sequence_positions(keys: np.ndarray) -> np.ndarray:
    """Position of each row within its run of equal ``keys`` (rows already sorted by key, then frame)."""
    N = len(keys)
    if N == 0:
        return np.zeros(0, dtype=np.int64)
    start = np.r_[True, keys[1:] != keys[:-1]]
    idx = np.arange(N)
    first = np.maximum.accumulate(np.where(start, idx, 0))
    return idx - first


def continuation_anchors(end: int, chunk: int = CHUNK, coarse_stride: int = COARSE_STRIDE) -> list[int]:
    """Positions of a trial whose solutions the frames from ``end`` on start from (``solve_sequence``'s levels:
    a frame starts from the one 1, chunk, 2·chunk, … or coarse_stride positions before it; by default 1, 32, 64,
    128 or 256): the frame ``end − 1`` and the last multiple of 2·chunk, 4·chunk, … and coarse_stride before
    ``end``."""
    if end <= 0:
        return []
    mults = {coarse_stride}
    m = 2 * chunk
    while m < coarse_stride:
        mults.add(m)
        m *= 2
    return sorted({end - 1} | {(end - 1) // m * m for m in mults})


def solve_sequence(hand: HandModel, targets: np.ndarray, fingers: Sequence[str], seq: np.ndarray | None = None, *,
                   q_cold: np.ndarray | None = None, progress: Callable[[int], None] | None = None,
                   pos0: int = 0, history: Mapping[int, tuple[np.ndarray, float]] | None = None,
                   chunk: int = CHUNK, coarse_stride: int = COARSE_STRIDE, **kw) -> IKResult:
    """``solve_ik`` with warm starts inside sequences: ``seq`` (N,) labels the trial of each row, rows of a trial
    consecutive and in frame order.  ``seq=None`` treats every row as independent (all cold starts).

    A trial solved in pieces: the rows' first trial continues one whose first ``pos0`` frames were solved
    before; ``history`` maps their positions ``continuation_anchors(pos0)`` to (q, residual) of those solutions,
    so every frame starts from the same solution as in one solve of the whole trial (the same result).

    ``chunk`` (a power of two), ``coarse_stride`` (chunk times a power of two): the levels of warm starts below."""
    if chunk < 1 or coarse_stride < chunk or coarse_stride % chunk or (coarse_stride // chunk) & (coarse_stride // chunk - 1):
        raise ValueError(f"solve_sequence: expected coarse_stride = chunk x a power of two, found chunk {chunk}, "
                         f"coarse_stride {coarse_stride}")
    N = targets.shape[0]
    if seq is None:
        r = solve_ik(hand, targets, fingers, q_cold, **kw)
        if progress:
            progress(N)
        return r
    seq = np.asarray(seq)
    pos = sequence_positions(seq)
    first = np.zeros(N, bool)
    if pos0 and N:
        first = np.cumsum(np.r_[True, seq[1:] != seq[:-1]]) == 1
        pos[first] += pos0
    q = np.zeros((N, hand.n_joints))
    ferr = np.zeros((N, len(fingers)))
    iters = np.zeros(N, dtype=np.int64)
    res_all = np.zeros(N)
    tol = kw.get("tol", 1e-3)
    # coarse frames (every coarse_stride-th of a trial) one after another, each warm-started from the coarse
    # frame before it (batched across trials); then the levels in between, each one batched solve
    levels = [(pos == 0, 0)]
    for c in arrays.distinct(pos[(pos % coarse_stride == 0) & (pos > 0)]).tolist():
        levels.append((pos == c, coarse_stride))
    s = coarse_stride // 2
    while s >= chunk:
        levels.append(((pos % (2 * s)) == s, s))
        s //= 2
    # inside each chunk of ``chunk`` frames, frame after frame from the previous frame (batched across chunks and
    # trials): on redundant fingers the solver then stays on one branch, only chunk starts can switch
    for j in range(1, chunk):
        levels.append((pos % chunk == j, 1))
    for mask, stride in levels:
        rows = np.flatnonzero(mask)
        if not rows.size:
            continue
        if stride == 0:
            q0 = None if q_cold is None else np.broadcast_to(q_cold, (N, hand.n_joints))[rows]
        else:
            src = rows - stride
            # solved earlier, same trial (pos >= stride); in the piece before for a continued trial's first frames
            ext = np.flatnonzero(first[rows] & (pos[rows] - stride < pos0)) if pos0 else np.zeros(0, np.int64)
            q0 = q[src] if not ext.size else q[np.maximum(src, 0)]
            prev = np.nan_to_num(res_all[np.maximum(src, 0)])
            for i in ext.tolist():
                q0[i], prev[i] = history[int(pos[rows[i]] - stride)][0], np.nan_to_num(history[int(pos[rows[i]] - stride)][1])
        r = solve_ik(hand, targets[rows], fingers, q0, **(kw if stride == 0 else {**kw, "restarts": 0}))
        # a warm start can sit in the wrong basin after a jump: retry those from the cold start (+ random restarts)
        # retry only frames whose error jumped against the frame they started from: a smoothly varying error
        # along the trial is an unreachable stretch of targets, and restarts would not help there
        thr = max(10 * kw.get("stop_tol", 1e-6), 1e-5)
        if not stride:
            prev = np.zeros(rows.size)
        bad = np.flatnonzero((r.residual > thr) & (r.residual > 2 * prev + 1e-4))
        if bad.size and stride:
            q0b = None if q_cold is None else np.broadcast_to(q_cold, (N, hand.n_joints))[rows[bad]]
            rb = solve_ik(hand, targets[rows[bad]], fingers, q0b, **kw)
            better = np.nan_to_num(rb.residual, nan=np.inf) < np.nan_to_num(r.residual[bad], nan=np.inf)
            sel = bad[better]
            r.q[sel], r.finger_err[sel], r.residual[sel] = rb.q[better], rb.finger_err[better], rb.residual[better]
            r.iterations[bad] += rb.iterations
        q[rows], ferr[rows], iters[rows] = r.q, r.finger_err, r.iterations
        res_all[rows] = r.residual
        if progress:
            progress(rows.size)
    res = _max_err(ferr)
    return IKResult(q, ferr, res, iters, np.nan_to_num(res, nan=np.inf) < tol, tuple(fingers))


# --------------------------------------------------------------------------- vector tasks: the solver of every objective
@dataclass(frozen=True)
class Point:
    """A point of the robot hand, in the hand frame: the palm origin (``palm``), a finger's base (``base``: where
    its own, scalable part starts — fixed in the palm), the origin of the finger's chain joint ``index``
    (``joint``: a knuckle; for a URDF, the origin of that joint's child link) or its fingertip (``tip``)."""
    kind: str
    finger: str = ""
    index: int = 0

    def __str__(self) -> str:
        if self.kind == "palm":
            return "palm"
        return f"{self.finger}_joint{self.index}" if self.kind == "joint" else f"{self.finger}_{self.kind}"


@dataclass(frozen=True)
class VectorTask:
    """Robot vector ``task − origin`` that should equal a target vector (m, hand frame)."""
    origin: Point
    task: Point


@dataclass
class TaskResult:
    q: np.ndarray            # (N, n_joints)
    err: np.ndarray          # (N, K) m, |target − robot vector| per task
    iterations: np.ndarray   # (N,) solver iterations of the frame's chunk


def _finger_points(hand: HandModel, ch: Chain, q: np.ndarray, joints: Sequence[int]):
    """Fingertip and chain-joint origins of one finger chain with their Jacobians w.r.t. the variables of
    ``ch.C``: {("tip", 0) | ("joint", k): (pos (B, 3), J (B, 3, nv))} from one FK pass."""
    p, _, ax, org, kinds = hand._chain_fk(ch, q, want_axes=True)
    out = {}
    for key, pt in [(("tip", 0), p.T)] + [(("joint", k), org[k]) for k in joints]:
        d = pt[None] - org                      # (m, 3, B): joint origin → point
        Jc = np.empty((3, len(kinds), q.shape[0]))
        Jc[0] = ax[:, 1] * d[:, 2] - ax[:, 2] * d[:, 1]
        Jc[1] = ax[:, 2] * d[:, 0] - ax[:, 0] * d[:, 2]
        Jc[2] = ax[:, 0] * d[:, 1] - ax[:, 1] * d[:, 0]
        for j, kind in enumerate(kinds):
            if kind == "P":
                Jc[:, j] = ax[j]
        if key[0] == "joint":
            Jc[:, key[1]:] = 0.0                # joints from the point's own one on do not move it
        out[key] = (np.ascontiguousarray(pt.T), lin(np.ascontiguousarray(Jc.transpose(2, 0, 1)), ch.C))
    return out


def task_points(tasks: Sequence[VectorTask]) -> tuple[list[Point], np.ndarray]:
    """The points of ``tasks`` that move with the joints (tips and knuckles, in order of first use; the palm and the
    finger bases are fixed in the hand frame) and the incidence D (K, P): task k's Jacobian is Σ_p D[k, p]·J_p."""
    pts, D = _task_points(tuple(tasks))     # (every evaluation of a solve asks: 2 % of Shadow DexPilot's solve)
    return list(pts), D.copy()


@lru_cache(maxsize=64)
def _task_points(tasks: tuple[VectorTask, ...]) -> tuple[tuple[Point, ...], np.ndarray]:
    pts: list[Point] = []
    for t in tasks:
        for p in (t.origin, t.task):
            if p.kind in ("tip", "joint") and p not in pts:
                pts.append(p)
    D = np.zeros((len(tasks), len(pts)))
    for k, t in enumerate(tasks):
        if t.task in pts:
            D[k, pts.index(t.task)] += 1.0
        if t.origin in pts:
            D[k, pts.index(t.origin)] -= 1.0
    return tuple(pts), D


def _points_fk(hand: HandModel, tasks: Sequence[VectorTask], q: np.ndarray, chains: Mapping[str, Chain] | None = None):
    """Robot vectors (B, K, 3) at q (B, nv) and the Jacobians (B, P, 3, nv) of the tasks' moving points
    (``task_points``: a task's Jacobian is their difference); ``chains``: the fingers' chains restricted to the
    variables of q (default: the hand's own, q all independent joints)."""
    B, n = q.shape
    chains = chains or {c.finger: c for c in hand.chains}
    need: dict[str, set] = {}
    for t in tasks:
        for p in (t.origin, t.task):
            if p.kind in ("tip", "joint"):
                need.setdefault(p.finger, set()).add(p.index if p.kind == "joint" else -1)
    fk = {f: _finger_points(hand, chains[f], q, sorted(k for k in ks if k >= 0)) for f, ks in need.items()}
    bases = hand.finger_bases() if any(p.kind == "base" for t in tasks for p in (t.origin, t.task)) else {}

    def get(p: Point):
        if p.kind == "tip":
            return fk[p.finger][("tip", 0)]
        if p.kind == "joint":
            return fk[p.finger][("joint", p.index)]
        if p.kind == "base":
            return np.broadcast_to(bases[p.finger], (B, 3)), None
        return np.zeros((B, 3)), None

    V = np.empty((B, len(tasks), 3))
    for k, t in enumerate(tasks):
        V[:, k] = get(t.task)[0] - get(t.origin)[0]
    # the moving points' Jacobians, not the tasks': DexPilot's 10-15 fingertip pairs share 4-5 tips
    pts = task_points(tasks)[0]
    JP = np.empty((B, len(pts), 3, n))
    for i, p in enumerate(pts):
        JP[:, i] = get(p)[1]
    return V, JP


def robot_vectors(hand: HandModel, tasks: Sequence[VectorTask], q: np.ndarray) -> np.ndarray:
    """The robot vectors (N, K, 3) of ``tasks`` at joint angles q (N, n)."""
    q = np.atleast_2d(np.asarray(q, float))
    B = q.shape[0]
    # positions only: the solver's _points_fk also builds the (B, K, 3, n) Jacobians, 0.1 s for 8,192 DexPilot
    # frames that only want their errors
    need: dict[str, bool] = {}
    for t in tasks:
        for p in (t.origin, t.task):
            if p.kind in ("tip", "joint"):
                need[p.finger] = need.get(p.finger, False) or p.kind == "joint"
    fk = {f: hand._chain_fk(hand.chain(f), q, want_axes=j) for f, j in need.items()}
    bases = hand.finger_bases() if any(p.kind == "base" for t in tasks for p in (t.origin, t.task)) else {}

    def at(p: Point) -> np.ndarray:
        if p.kind == "tip":
            return fk[p.finger][0]
        if p.kind == "joint":
            return fk[p.finger][3][p.index].T
        if p.kind == "base":
            return np.broadcast_to(bases[p.finger], (B, 3))
        return np.zeros((B, 3))

    V = np.empty((B, len(tasks), 3))
    for k, t in enumerate(tasks):
        V[:, k] = at(t.task) - at(t.origin)
    return V


def _normal_equations(JP: np.ndarray, om: np.ndarray, r: np.ndarray, D: np.ndarray,
                      plain: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Newton blocks Σ_k ω_k J_kᵀJ_k (B, n, n) and gradients Σ_k ω_k J_kᵀr_k (B, n) of tasks whose Jacobians
    are J_k = Σ_p D_kp J_p over their moving points (``task_points``; JP (B, P, 3, n), ω (B, K), r (B, K, 3)).
    ``plain``: D is the identity (each task one point from the palm)."""
    B, P, _, n = JP.shape
    if plain:
        so = np.sqrt(om)
        Jw = (JP * so[:, :, None, None]).reshape(B, 3 * P, n)
        A = np.swapaxes(Jw, 1, 2) @ Jw
        return A, (np.swapaxes(Jw, 1, 2) @ (r * so[:, :, None]).reshape(B, 3 * P, 1))[:, :, 0]
    # Σ_pq W_pq J_pᵀJ_q with W = Dᵀ diag(ω) D: products over the P points (3P rows), not the K tasks (3K rows):
    # DexPilot's 15 vectors on Shadow (fingertip pairs and palm → tip) move 5 tips
    Jt = np.swapaxes(JP.reshape(B, 3 * P, n), 1, 2)
    A = Jt @ ((D.T @ (om[:, :, None] * D)) @ JP.reshape(B, P, 3 * n)).reshape(B, 3 * P, n)
    return A, (Jt @ (D.T @ (om[:, :, None] * r)).reshape(B, 3 * P, 1))[:, :, 0]


def _huber(r: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """Huber loss of residual norms r and its IRLS weight ρ'(r)/r."""
    if not np.isfinite(delta):
        return 0.5 * r * r, np.ones_like(r)
    quad = r <= delta
    loss = np.where(quad, 0.5 * r * r, delta * (r - 0.5 * delta))
    return loss, np.where(quad, 1.0, delta / np.maximum(r, 1e-300))


def _banded_solve(A: np.ndarray, off: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve the block-tridiagonal system of chunks of frames: diagonal blocks A (B, n, n) (symmetric positive
    definite), off-diagonal blocks −diag(off[t]) (B, n) between frame t and t+1; rhs (B, n).  One banded
    Cholesky (LAPACK pbsv) over all B·n unknowns: every frame of every chunk in one solve."""
    B, n = rhs.shape
    if not off.any():
        return np.linalg.solve(A, rhs[:, :, None])[:, :, 0]
    # LAPACK lower band storage ab[i − j, j] = A[i, j] (i >= j), built in Fortran order, as LAPACK reads it: the band
    # column of unknown (frame b, joint j) is row j of block b from its diagonal on (A is symmetric: a contiguous
    # slice), zeros, and the coupling to the frame after (band row n); no transposing copy by the wrapper.  Lower,
    # not upper, storage: pbtf2 then scales and updates contiguous columns, not strided rows (Allegro DexPilot's
    # 16-joint systems of 512 frames: 1.06 instead of 1.42 ms per LAPACK call)
    T = np.zeros((B, n, n + 1))
    for j in range(n):
        T[:, j, :n - j] = A[:, j, j:]
    T[:-1, :, n] = -off[:-1]
    ab = T.reshape(B * n, n + 1).T
    # LAPACK itself, not scipy's solveh_banded around it: its argument checks and copies cost 0.03-0.4 ms of each
    # 0.5-1.7 ms call, and the coupled DexPilot solve makes ~600 of them
    if n == 1:   # tridiagonal: ptsv, as solveh_banded does
        _, _, x, info = lapack().dptsv(ab[0].copy(), ab[1, :-1].copy(), rhs.reshape(-1), 1, 1, 0)
    else:
        _, x, info = lapack().dpbsv(ab, rhs.reshape(-1), lower=1, overwrite_ab=1, overwrite_b=0)
    if info:
        what = f"leading minor {info} not positive definite" if info > 0 else f"illegal value in argument {-info}"
        raise np.linalg.LinAlgError(f"banded solve (LAPACK {'ptsv' if n == 1 else 'pbsv'}): {what}")
    return x.reshape(B, n)


_LAPACK: list = []


def lapack():
    """scipy's LAPACK wrappers, the module ``scipy.linalg.lapack`` exports (``dpbsv``, ``dptsv``, ...), loaded
    straight from its extension module ``scipy.linalg._flapack``: importing ``scipy.linalg`` costs 0.2 s of a
    ``fit retarget`` (its ``__init__`` clones numpy's namespace for the array API, importing ``numpy.f2py`` and
    ``numpy.testing`` on the way), and the solver needs only these.  Loading it also loads scipy's OpenBLAS, so
    call it before limiting BLAS threads.  Falls back to ``scipy.linalg.lapack`` where the module is not found."""
    if not _LAPACK:
        import sys

        name = "scipy.linalg._flapack"
        mod = sys.modules.get(name)
        if mod is None:
            try:
                import importlib.machinery
                import importlib.util
                from pathlib import Path

                spec = importlib.util.find_spec("scipy")   # (finds the package without running its __init__)
                d = Path(spec.origin).parent / "linalg"
                f = next(d / f"_flapack{x}" for x in importlib.machinery.EXTENSION_SUFFIXES if (d / f"_flapack{x}").is_file())
                fspec = importlib.util.spec_from_file_location(name, f)
                mod = importlib.util.module_from_spec(fspec)
                fspec.loader.exec_module(mod)
                mod.dpbsv, mod.dptsv   # noqa: B018  (the functions the solver calls: else the fallback)
                sys.modules[name] = mod   # (a later `import scipy.linalg` takes this one: loaded once)
            except (ImportError, AttributeError, StopIteration, OSError):
                from scipy.linalg import lapack as mod
        _LAPACK.append(mod)
    return _LAPACK[0]


def solve_tasks(hand: HandModel, tasks: Sequence[VectorTask], targets: np.ndarray, weights: np.ndarray,
                q_init: np.ndarray, seq: np.ndarray | None = None, *, huber_delta: float = np.inf,
                step_weight: float = 0.0, chunk: int = 512, max_iter: int = 10, stop_tol: float = 1e-9,
                progress: Callable[[int], None] | None = None, pos0: int = 0,
                q_before: np.ndarray | None = None, stop_gain: float = STOP_GAIN) -> TaskResult:
    """Joint angles whose robot vectors match ``targets`` (N, K, 3) m: minimises, per trial,

        Σ_t Σ_k w_tk·huber(|target_tk − v_k(q_t)|) + ½·λ·Σ_t |q_t − q_{t−1}|²,   λ = step_weight·L²

    (L the mean finger length, so the weight is scale free) by Levenberg–Marquardt with Huber weights (IRLS),
    joint limits by projection plus an active set, couplings through the independent variables.

    Rows are frames, sorted by trial (``seq`` labels; ``None``: every row independent) then frame.  A trial is
    cut into chunks of ``chunk`` frames solved one after another; the frames of a chunk — of every trial at once —
    are one vectorised solve whose normal equations couple neighbouring frames through the step term (a
    block-tridiagonal system, one banded Cholesky per iteration), so a redundant finger that sits on different
    but equivalent postures in neighbouring frames is pulled onto one smooth path.  The first frame of a chunk
    takes its step from the last solution of the chunk before it, so the trajectory stays continuous across
    chunk boundaries.  ``q_init`` (N, n) is the start of every frame (e.g. the per-frame position solve);
    ``weights`` (N, K) (0 switches a task off for a frame; NaN targets must have 0).

    A trial solved in pieces: the rows' first trial continues at position ``pos0``, ``q_before`` (n,) the solution
    of the frame before (the piece before's last): the first row takes its step from it, as from a chunk before.

    With the step term, a segment (a trial's frames in a chunk) also stops once an accepted step lowers its cost by
    less than ``stop_gain`` of it (Levenberg–Marquardt's relative function tolerance; ``STOP_GAIN``)."""
    targets = np.asarray(targets, float)
    N, K = targets.shape[:2]
    W = np.where(np.isfinite(targets).all(axis=2), np.asarray(weights, float), 0.0)
    T = np.nan_to_num(targets)
    if seq is None:
        pos = np.zeros(N, dtype=np.int64)
    else:
        seq = np.asarray(seq)
        pos = sequence_positions(seq)
        if pos0 and N:
            pos[np.cumsum(np.r_[True, seq[1:] != seq[:-1]]) == 1] += pos0
    cont = seq is not None and pos0 > 0 and q_before is not None and N > 0
    lengths = hand.finger_lengths()
    L = float(np.mean(list(lengths.values()))) if lengths else 0.1
    lam = float(step_weight) * L * L if seq is not None else 0.0
    q = np.clip(np.array(q_init, float), hand.lower, hand.upper)
    err = np.full((N, K), np.nan)
    iters = np.zeros(N, dtype=np.int64)
    # tasks that share no joint variable are independent problems (a palm → tip vector per finger): each group is
    # solved on its own variables, so the systems stay small (block-diagonal structure left out).  Groups of the
    # same size (joints, tasks) are stacked into one batched solve, as if they were trials of their own: one
    # Levenberg–Marquardt loop for all fingers instead of one per finger
    buckets: dict[tuple, list] = {}
    for ks, v in _task_groups(hand, tasks):
        D = task_points([tasks[k] for k in ks])[1]
        buckets.setdefault((len(ks), len(v), D.shape, D.tobytes()), []).append((ks, v))
    for members in buckets.values():
        parts = [([tasks[k] for k in ks], {c.finger: replace(c, C=c.C[:, v]) for c in hand.chains}, T[:, ks], W[:, ks],
                  q[:, v], hand.lower[v], hand.upper[v], np.asarray(q_before, float)[v] if cont else None)
                 for ks, v in members]
        res = _solve_task_group(hand, parts, pos, lam, L * L, huber_delta, chunk, max_iter, stop_tol,
                                stop_gain if lam else 0.0)
        for (ks, v), (qg, eg, ig) in zip(members, res):
            q[:, v], err[:, ks] = qg, eg
            iters += ig
    if progress:
        progress(N)
    return TaskResult(q, err, iters)


def _task_groups(hand: HandModel, tasks: Sequence[VectorTask]) -> list[tuple[list[int], np.ndarray]]:
    """Tasks grouped by shared independent joints (union–find), with each group's variables."""
    def vars_of(t):
        s = set()
        for p in (t.origin, t.task):
            if p.kind in ("tip", "joint"):
                s |= set(hand.chain(p.finger).vars.tolist())
        return s
    sets = [vars_of(t) for t in tasks]
    comps = _overlap_components(sets, skip_empty=True)
    return [(ks, np.array(sorted(set().union(*(sets[k] for k in ks))), dtype=int)) for ks in comps]


def _solve_task_group(hand, parts, pos, lam, scale, huber_delta, chunk, max_iter, stop_tol, stop_gain=0.0):
    """Solve G task groups of equal size at once; ``parts``: per group (tasks, chains, T (N, K, 3), W (N, K),
    q_init (N, n), lo (n,), hi (n,), q_before (n,) or None).  In each chunk the groups' frames are stacked group
    after group (G·B rows), each group's rows a trial of its own for the step term and the step acceptance.
    Returns per group (q, err, iterations)."""
    G = len(parts)
    N, K = parts[0][2].shape[:2]
    n = parts[0][4].shape[1]
    ck = pos // max(1, int(chunk))
    qs = [pt[4].copy() for pt in parts]
    errs = [np.full((N, K), np.nan) for _ in parts]
    its = [np.zeros(N, dtype=np.int64) for _ in parts]
    for k in (arrays.distinct(ck).tolist() if N else []):
        R = np.flatnonzero(ck == k)
        B1 = R.size
        B = G * B1
        p = pos[R]
        prev_in1 = p % chunk != 0                   # the frame before is in this solve (same chunk)
        prev_fixed1 = (p == k * chunk) & (p > 0)    # the frame before ends the previous chunk (solved)
        prev_in, prev_fixed = np.tile(prev_in1, G), np.tile(prev_fixed1, G)
        qprev_fixed = np.concatenate([q[np.maximum(R - 1, 0)] for q in qs])
        for gi, pt in enumerate(parts):
            if pt[7] is not None and R[0] == 0:     # row 0 continues a trial: the frame before is the piece before's
                prev_in[gi * B1], prev_fixed[gi * B1] = False, True
                qprev_fixed[gi * B1] = pt[7]
        next_in = np.r_[prev_in[1:], False]
        next_in[B1 - 1::B1] = False                 # a group's last row: the next group's first is no neighbour
        lo = np.repeat(np.stack([pt[5] for pt in parts]), B1, axis=0)
        hi = np.repeat(np.stack([pt[6] for pt in parts]), B1, axis=0)
        qc = np.clip(np.concatenate([pt[4][R] for pt in parts]), lo, hi)
        cm = (prev_in | prev_fixed).astype(float)
        cp = next_in.astype(float)
        tg = np.concatenate([pt[2][R] for pt in parts])
        wt = np.concatenate([pt[3][R] for pt in parts])

        # frames coupled by the step term form segments (a trial's part of the chunk, one group's): a step is accepted
        # or rejected per segment, on the segment's whole cost, as Levenberg–Marquardt on the coupled problem; a
        # segment that has converged leaves the solve (its rows drop out of every array), the others go on
        seg = np.cumsum(~prev_in) - 1
        nseg = int(seg[-1]) + 1 if B else 0
        ia = np.arange(B)                       # the rows still solved
        qfull, rnfull = qc.copy(), np.zeros((B, K))
        itrow = np.zeros(B, dtype=np.int64)
        tga, wta, loa, hia, cma, cpa = tg, wt, lo, hi, cm, cp
        pin, pfix, qpf, sega = prev_in, prev_fixed, qprev_fixed, seg

        D = task_points(parts[0][0])[1]
        plain = D.shape == (K, K) and np.array_equal(D, np.eye(K))   # each task one point from the palm (position, vector)

        def evaluate(qv, rows, tga, wta, B1=B1):
            if G == 1:
                V, JV = _points_fk(hand, parts[0][0], qv, parts[0][1])
            else:
                cut = np.searchsorted(rows, np.arange(G + 1) * B1)
                fk = [_points_fk(hand, pt[0], qv[cut[gi]:cut[gi + 1]], pt[1]) for gi, pt in enumerate(parts)
                      if cut[gi + 1] > cut[gi]]
                V, JV = np.concatenate([a for a, _ in fk]), np.concatenate([b for _, b in fk])
            r = tga - V
            rn = np.sqrt(np.einsum("bki,bki->bk", r, r))
            loss, irls = _huber(rn, huber_delta)
            return r, rn, np.einsum("bk,bk->b", wta, loss), JV, wta * irls

        def prev_of(qv, pin, pfix, qpf):
            out = np.where(pfix[:, None], qpf, qv)
            out[1:] = np.where(pin[1:, None], qv[:-1], out[1:])
            return out

        def step_cost(qv, cma, *links):
            d = qv - prev_of(qv, *links)
            return 0.5 * lam * cma * np.einsum("bi,bi->b", d, d)

        links = (pin, pfix, qpf)
        r, rn, f, JV, om = evaluate(qc, ia, tga, wta)
        F = np.bincount(sega, f + step_cost(qc, cma, *links), nseg)
        mu = np.full(nseg, 1e-3 * scale)
        diag = np.arange(n)
        base = None
        for _ in range(max_iter):
            Ba = ia.size
            itrow[ia] += 1
            if base is None:
                # Gauss–Newton blocks Σ ω JᵀJ and gradients Σ ω Jᵀr, plus the step terms to both neighbours (kept
                # while steps are rejected: only the damping changes then)
                A0, g = _normal_equations(JV, om, r, D, plain)
                if lam:
                    qnext = np.r_[qc[1:], qc[-1:]]
                    g -= lam * (cma[:, None] * (qc - prev_of(qc, *links)) + cpa[:, None] * (qc - qnext))
                    A0[:, diag, diag] += (lam * (cma + cpa))[:, None]
                lo_, hi_ = qc <= loa + 1e-12, qc >= hia - 1e-12
                base = A0, g, lo_, hi_
            A0, g, lo_, hi_ = base
            A = A0.copy()
            A[:, diag, diag] += mu[sega][:, None]
            off = np.broadcast_to((lam * cpa)[:, None], (Ba, n))
            # active set: joints on a limit that the step pushes outwards leave it (their rows and columns become
            # identity).  First guess: those the gradient pushes outwards; a joint on a limit that the reduced
            # step still pushes outwards joins them and the step is solved again
            out = (lo_ & (g < 0)) | (hi_ & (g > 0))
            for _a in range(2):
                keep = ~out
                if out.any():
                    # only the few rows and columns of the joints left out are cleared (products with the (B, n, n)
                    # masks were 9 % of the coupled DexPilot solve)
                    bi, ji = np.nonzero(out)
                    Ak = A.copy()
                    Ak[bi, ji, :] = 0.0
                    Ak[bi, :, ji] = 0.0
                    Ak[bi, ji, ji] = 1.0
                    dq = _banded_solve(Ak, off * np.r_[keep[:-1] & keep[1:], np.ones((1, n), bool)],
                                       np.where(keep, g, 0.0))
                else:
                    dq = _banded_solve(A, off, g)
                more = keep & ((lo_ & (dq < 0)) | (hi_ & (dq > 0)))
                if not more.any():
                    break
                out = out | more
            dq = np.where(out, 0.0, dq)
            qn = np.clip(qc + dq, loa, hia)
            r2, rn2, f2, JV2, om2 = evaluate(qn, ia, tga, wta)
            F2 = np.bincount(sega, f2 + step_cost(qn, cma, *links), nseg)
            oks = F2 <= F
            ok = oks[sega]
            gain = np.where(oks, F - F2, 0.0)
            if ok.all():
                qc, r, rn, JV, om = qn, r2, rn2, JV2, om2
            elif ok.any():
                qc = np.where(ok[:, None], qn, qc)
                r = np.where(ok[:, None, None], r2, r)
                rn = np.where(ok[:, None], rn2, rn)
                JV = np.where(ok[:, None, None, None], JV2, JV)
                om = np.where(ok[:, None], om2, om)
            if ok.any():
                base = None
            F = np.where(oks, F2, F)
            mu = np.where(oks, np.maximum(mu * 0.2, 1e-12 * scale), mu * 8.0)
            step = np.zeros(nseg)
            np.maximum.at(step, sega, np.abs(dq).max(axis=1))
            # a segment is done when no step moves it any more, or its damping is so large that no step helps
            # (a local minimum)
            done = (oks & ((step < stop_tol) | (gain <= np.maximum(1e-15 * scale, stop_gain) * np.maximum(F, 1e-30)))) \
                | (mu > 1e8 * scale)
            if done.all():
                break
            if done.any():
                fin = done[sega]
                qfull[ia[fin]], rnfull[ia[fin]] = qc[fin], rn[fin]
                kp = ~fin
                newid = np.cumsum(~done) - 1
                ia, qc, r, rn, JV, om = ia[kp], qc[kp], r[kp], rn[kp], JV[kp], om[kp]
                tga, wta, loa, hia, cma, cpa = tga[kp], wta[kp], loa[kp], hia[kp], cma[kp], cpa[kp]
                links, sega = tuple(x[kp] for x in links), newid[sega[kp]]
                mu, F, nseg = mu[~done], F[~done], int((~done).sum())
                base = None
        qfull[ia], rnfull[ia] = qc, rn
        for gi in range(G):
            rows = slice(gi * B1, (gi + 1) * B1)
            qs[gi][R] = qfull[rows]
            errs[gi][R] = np.where(wt[rows] > 0, rnfull[rows], np.nan)
            its[gi][R] = itrow[rows]
    return [(qs[gi], errs[gi], its[gi]) for gi in range(G)]
