"""Fingertip retargeting by closed-loop inverse kinematics, batched over frames (SPEC §7).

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
random in-limit starts and keep the best pose; an unreachable target ends at the
closest pose found and is flagged ``reached = False``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable, Mapping, Sequence

import numpy as np

from .handmodel import Chain, HandModel, manipulability

COARSE_STRIDE = 256
CHUNK = 32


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


def _make_groups(hand: HandModel, fingers: Sequence[str]) -> list[_Group]:
    chains = [hand.chain(f) for f in fingers]
    sets = [set(c.vars.tolist()) for c in chains]
    parent = list(range(len(chains)))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i
    for i in range(len(chains)):
        for j in range(i + 1, len(chains)):
            if sets[i] & sets[j]:
                parent[find(i)] = find(j)
    comps: dict[int, list[int]] = {}
    for i in range(len(chains)):
        comps.setdefault(find(i), []).append(i)
    out = []
    for members in comps.values():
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


def _seed_table(hand: HandModel, g: _Group, seed: int = 12345):
    """Random in-limit configurations of a finger group and a KD-tree of their fingertips: the nearest
    samples to a target are cold starts that sit in the right basin far more often than a fixed start."""
    from scipy.spatial import cKDTree

    key = f"seed:{tuple(g.vars.tolist())}:{tuple(c.finger for c in g.chains)}"
    if key not in hand._cache:
        lo, hi = hand.lower[g.vars], hand.upper[g.vars]
        rng = np.random.default_rng(seed)
        n = SEED_SAMPLES if len(g.vars) > 1 else 512
        Q = lo + rng.random((n, len(g.vars))) * (hi - lo)
        Q = np.vstack([0.5 * (lo + hi), np.clip(0.0, lo, hi), Q])
        P = _fk(hand, g, Q).reshape(len(Q), -1)
        hand._cache[key] = (Q, cKDTree(P))
    return hand._cache[key]


def _dls_step(J: np.ndarray, e: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """Δq = Jᵀ(JJᵀ+μI)⁻¹e, solved in the smaller of the task/joint dimensions."""
    m, n = J.shape[1], J.shape[2]
    Jt = np.swapaxes(J, 1, 2)
    if n <= m:
        A = Jt @ J
        A[:, np.arange(n), np.arange(n)] += mu[:, None]
        return np.linalg.solve(A, (Jt @ e[:, :, None]))[:, :, 0]
    A = J @ Jt
    A[:, np.arange(m), np.arange(m)] += mu[:, None]
    return (Jt @ np.linalg.solve(A, e[:, :, None]))[:, :, 0]


def _solve_group(hand: HandModel, g: _Group, targets: np.ndarray, q0: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 method: str, max_iter: int, stop_tol: float, gain: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Solve one finger group for all frames. targets (N,k,3), q0 (N,nv). Returns q, per-finger error (N,k), iterations."""
    N, k = targets.shape[:2]
    q = np.clip(q0, lo, hi)
    p, J = _fk_jac(hand, g, q)
    e = (targets - p).reshape(N, 3 * k)
    E = np.einsum("ij,ij->i", e, e)
    ferr = np.linalg.norm((targets - p), axis=2)
    iters = np.zeros(N, dtype=np.int64)
    # initial damping relative to the Jacobian scale (m²/rad²): scale-free across hand sizes
    scale = np.einsum("ijk,ijk->i", J, J) / max(1, J.shape[2]) + 1e-12
    mu = 1e-3 * scale
    active = np.flatnonzero(ferr.max(axis=1) > stop_tol)
    eps_lim = 1e-12
    for _ in range(max_iter):
        if active.size == 0:
            break
        Ja, ea, qa = J[active], e[active], q[active]
        if method == "dls":
            dq = _dls_step(Ja, ea, mu[active])
            # active set: joints on a limit and pushed outwards leave the step
            out = ((qa <= lo + eps_lim) & (dq < 0)) | ((qa >= hi - eps_lim) & (dq > 0))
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
        qn = np.clip(qa + dq, lo, hi)
        pn, Jn = _fk_jac(hand, g, qn)
        en = (targets[active] - pn).reshape(active.size, 3 * k)
        En = np.einsum("ij,ij->i", en, en)
        iters[active] += 1
        if method == "dls":
            ok = En < E[active]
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
            stalled = (mu[active] > 1e6 * scale[active]) | (ok & (step < 1e-13))
        else:
            stalled = (step < 1e-13) | slow
        done = (ferr[active].max(axis=1) <= stop_tol) | stalled
        active = active[~done]
    return q, ferr, iters


def solve_ik(hand: HandModel, targets: np.ndarray, fingers: Sequence[str], q0: np.ndarray | None = None, *,
             method: str = "dls", tol: float = 1e-3, stop_tol: float = 1e-6, max_iter: int | None = None,
             gain: float = 1.0, restarts: int = 12, seed: int = 0) -> IKResult:
    """Joint angles whose fingertips reach ``targets`` (N, F, 3) m for ``fingers`` (robot finger names).

    ``q0`` (N, n) or (n,) is the start (default: the middle of the joint ranges); joints that move no
    targeted finger keep their start value (clipped into the limits)."""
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
    rng = np.random.default_rng(seed)
    n_near = max(1, restarts // 2 + 1)
    for g in _groups(hand, fingers):
        lo, hi = hand.lower[g.vars], hand.upper[g.vars]
        fcols = list(g.fingers)
        # frames with a missing target (NaN) for a finger of this group leave it unsolved (error NaN)
        valid = np.flatnonzero(np.isfinite(targets[:, fcols]).all(axis=(1, 2)))
        ferr[:, fcols] = np.nan
        if not valid.size:
            continue
        tg = targets[valid][:, fcols]
        N_all, N = N, valid.size
        Q, tree = _seed_table(hand, g)
        dist, near = tree.query(tg.reshape(N, -1), k=min(n_near, len(Q)))
        near, dist = near.reshape(N, -1), dist.reshape(N, -1)
        if cold:
            start = Q[near[:, 0]]
        else:
            # a warm start that is farther from the target than the nearest workspace sample (a jump in the
            # sequence) is replaced by that sample
            warm = q[np.ix_(valid, g.vars)]
            dw = np.linalg.norm((_fk(hand, g, warm) - tg).reshape(N, -1), axis=1)
            # (only for a clear jump: a nearby warm start keeps the solver on the branch of the previous frame)
            jump = (dw > 4 * dist[:, 0]) & (dw > 0.01)
            start = np.where(jump[:, None], Q[near[:, 0]], warm)
        qg, fe, it = _solve_group(hand, g, tg, start, lo, hi, method, max_iter, stop_tol, gain)
        iters[valid] += it
        # frames that stopped above the convergence threshold sit in a local minimum (often on a joint limit) or
        # have an unreachable target: retry them from random in-limit starts and keep the best pose.  A frame
        # leaves the retry set when it converges or after 5 (error under tol) or 2 (error above) restarts in a row
        # that did not improve it (an unreachable target lands in the same closest pose again and again).
        retry = max(10 * stop_tol, 1e-5)
        bad = np.flatnonzero(fe.max(axis=1) > retry)
        stale = np.zeros(bad.size, dtype=np.int64)
        for r in range(restarts if bad.size else 0):
            # first the next-nearest seed samples, then uniform random starts
            col = r + (1 if cold else 0)
            if col < near.shape[1]:
                starts = Q[near[bad, col]]
            else:
                starts = lo + rng.random((bad.size, len(g.vars))) * (hi - lo)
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
        ferr[np.ix_(valid, fcols)] = fe
        N = N_all
    res = _max_err(ferr)
    return IKResult(q, ferr, res, iters, np.nan_to_num(res, nan=np.inf) < tol, tuple(fingers))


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


def solve_sequence(hand: HandModel, targets: np.ndarray, fingers: Sequence[str], seq: np.ndarray | None = None, *,
                   q_cold: np.ndarray | None = None, progress: Callable[[int], None] | None = None, **kw) -> IKResult:
    """``solve_ik`` with warm starts inside sequences: ``seq`` (N,) labels the trial of each row, rows of a trial
    consecutive and in frame order.  ``seq=None`` treats every row as independent (all cold starts)."""
    N = targets.shape[0]
    if seq is None:
        r = solve_ik(hand, targets, fingers, q_cold, **kw)
        if progress:
            progress(N)
        return r
    pos = sequence_positions(np.asarray(seq))
    q = np.zeros((N, hand.n_joints))
    ferr = np.zeros((N, len(fingers)))
    iters = np.zeros(N, dtype=np.int64)
    res_all = np.zeros(N)
    tol = kw.get("tol", 1e-3)
    # coarse frames (every COARSE_STRIDE-th of a trial) one after another, each warm-started from the coarse
    # frame before it (batched across trials); then the levels in between, each one batched solve
    levels = [(pos == 0, 0)]
    for c in range(1, int(pos.max()) // COARSE_STRIDE + 1 if N else 1):
        levels.append((pos == c * COARSE_STRIDE, COARSE_STRIDE))
    s = COARSE_STRIDE // 2
    while s >= CHUNK:
        levels.append(((pos % (2 * s)) == s, s))
        s //= 2
    # inside each chunk of CHUNK frames, frame after frame from the previous frame (batched across chunks and
    # trials): on redundant fingers the solver then stays on one branch, only chunk starts can switch
    for j in range(1, CHUNK):
        levels.append((pos % CHUNK == j, 1))
    for mask, stride in levels:
        rows = np.flatnonzero(mask)
        if not rows.size:
            continue
        if stride == 0:
            q0 = None if q_cold is None else np.broadcast_to(q_cold, (N, hand.n_joints))[rows]
        else:
            q0 = q[rows - stride]  # solved earlier, same trial (pos >= stride)
        r = solve_ik(hand, targets[rows], fingers, q0, **(kw if stride == 0 else {**kw, "restarts": 0}))
        # a warm start can sit in the wrong basin after a jump: retry those from the cold start (+ random restarts)
        # retry only frames whose error jumped against the frame they started from: a smoothly varying error
        # along the trial is an unreachable stretch of targets, and restarts would not help there
        thr = max(10 * kw.get("stop_tol", 1e-6), 1e-5)
        prev = np.nan_to_num(res_all[rows - stride]) if stride else np.zeros(rows.size)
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


def finger_manipulability(hand: HandModel, q: np.ndarray, fingers: Sequence[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """finger → (σ1, σ2) of its translational Jacobian w.r.t. the independent joints that move it (SPEC §10).

    Joints shared with other fingers (a palm slide, a wrist) are left out when the finger has at least three
    joints of its own, as the DexCo paper does for its palm joint q1; otherwise all of its joints count."""
    out = {}
    shared = {}
    for ch in hand.chains:
        for v in ch.vars.tolist():
            shared[v] = shared.get(v, 0) + 1
    for f in fingers:
        ch = hand.chain(f)
        own = np.array([v for v in ch.vars.tolist() if shared[v] == 1], dtype=int)
        v = own if len(own) >= 3 else ch.vars
        _, J = hand._chain_fk_jac(ch, q, v)
        out[f] = manipulability(J)
    return out


# --------------------------------------------------------------------------- joint-to-joint mapping
def joint_map(q_src: np.ndarray, src_names: Sequence[str], mapping: Mapping[str, Mapping], hand: HandModel) -> np.ndarray:
    """The DEXMART paper's baseline: robot joints as a linear map of human joints, q_r = A·q_h + b, clipped to limits.

    ``mapping``: robot joint → {"terms": {human joint: coefficient}, "offset": rad}; robot joints not listed stay at
    zero (clipped into the limits)."""
    src = {n: i for i, n in enumerate(src_names)}
    A = np.zeros((hand.n_joints, len(src_names)))
    b = np.zeros(hand.n_joints)
    for rj, spec in mapping.items():
        if rj not in hand.joint_names:
            raise KeyError(rj)
        i = hand.joint_names.index(rj)
        for hj, c in spec.get("terms", {}).items():
            A[i, src[hj]] = float(c)
        b[i] = float(spec.get("offset", 0.0))
    q = np.asarray(q_src, float) @ A.T + b
    return np.clip(q, hand.lower, hand.upper)


# --------------------------------------------------------------------------- table level (DataFrames in, DataFrames out)
ID_COLUMNS = ("subject", "sample", "session", "trial", "frame", "grasp", "object")


def tip_columns(df, fingers: Sequence[str] = ("thumb", "index", "middle", "ring", "little")) -> list[str]:
    """Fingers with all three ``{finger}_tip_x/_y/_z`` columns in ``df``."""
    return [f for f in fingers if all(f"{f}_tip_{a}" in df.columns for a in "xyz")]


def tips_array(df, fingers: Sequence[str]) -> np.ndarray:
    return np.stack([df[[f"{f}_tip_{a}" for a in "xyz"]].to_numpy(dtype=float) for f in fingers], axis=1)


def fingertips_from_joints(hand: HandModel, q: np.ndarray, subjects: np.ndarray,
                           lengths: Mapping[str, Mapping[str, float]] | None) -> np.ndarray:
    """FK of the (per-subject scaled) model: glove joint angles → fingertips (N, F, 3) in the hand frame."""
    out = np.empty((len(q), len(hand.fingers), 3))
    for s in np.unique(subjects):
        rows = np.flatnonzero(subjects == s)
        L = (lengths or {}).get(s)
        h = hand.scaled({f: v for f, v in L.items() if f in hand.fingers and np.isfinite(v)}) if L else hand
        out[rows] = h.fingertips(q[rows])
    return out


def lengths_from_open_hand(hand: HandModel, tips_open: np.ndarray, fingers: Sequence[str]) -> dict[str, float]:
    """Per-finger lengths that make the scaled ``hand`` at zero best match measured open-hand fingertips
    (F, 3): the scale factor along the base→tip direction, k = (t − b)·(t0 − b)/|t0 − b|² (least squares)."""
    base = hand.finger_bases()
    tip0 = hand.fingertips(np.zeros((1, hand.n_joints)))[0]
    own = hand.finger_lengths()
    out = {}
    for i, f in enumerate(fingers):
        fi = hand.fingers.index(f)
        d0 = tip0[fi] - base[f]
        t = tips_open[i]
        if not np.all(np.isfinite(t)) or not np.any(d0):
            continue
        k = float(np.dot(t - base[f], d0) / np.dot(d0, d0))
        if k > 0:
            out[f] = k * own[f]
    return out


def sequence_keys(df) -> np.ndarray | None:
    """Trial label per row for warm starts (rows must be sorted by it then frame); None without a frame column."""
    if "frame" not in df.columns:
        return None
    keys = [c for c in ("subject", "session", "trial") if c in df.columns]
    return df[keys].astype(str).agg("\x1f".join, axis=1).to_numpy() if keys else np.zeros(len(df))


@dataclass
class FrameMap:
    """Reference-hand frame → robot-hand frame for fingertip targets: one rigid transform for the hand
    (SPEC §5's open-hand match) and, with per-finger alignment, a similarity per finger instead."""

    R: np.ndarray                     # (3, 3) whole-hand rotation
    t: np.ndarray                     # (3,)
    rms: float                        # open-hand match residual of the whole-hand transform (m)
    fingers: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)  # f → (M, b_ref, b_rob)

    def apply(self, targets: np.ndarray, finger_names: Sequence[str]) -> np.ndarray:
        out = targets @ self.R.T + self.t
        for j, f in enumerate(finger_names):
            if f in self.fingers:
                M, b_ref, b_rob = self.fingers[f]
                out[..., j, :] = (targets[..., j, :] - b_ref) @ M.T + b_rob
        return out


def finger_frame(hand: HandModel, finger: str) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(base, frame, length) of one finger: frame columns x = base → tip with all joints at zero (the
    open finger), y = the way the tip curls (towards its position at mid-range of the joint limits,
    made orthogonal to x), z = x × y; None when the finger does not curl away from its open line."""
    i = hand.fingers.index(finger)
    b = hand.finger_bases()[finger]
    x = hand.fingertips(hand.zero()[None])[0, i] - b
    length = float(np.linalg.norm(x))
    if length <= 0:
        return None
    x = x / length
    y = hand.fingertips(hand.mid()[None])[0, i] - b
    y = y - (y @ x) * x
    ny = float(np.linalg.norm(y))
    if ny < 0.05 * length:
        return None
    y = y / ny
    return b, np.stack([x, y, np.cross(x, y)], axis=1), length


def finger_alignment(reference: HandModel, robot: HandModel, fingers: Sequence[str]) -> dict[str, tuple]:
    """Per finger, the similarity p_robot = M·(p_ref − b_ref) + b_rob that puts the reference finger's
    base on the robot finger's, its open line on the robot's open line (lengths scaled) and its curl
    on the robot's curl: M = s·F_rob·F_refᵀ.  The open hands then coincide finger by finger, where
    one rigid transform for the hand leaves every difference in finger-base layout as target error."""
    out = {}
    for f in fingers:
        if f not in reference.fingers or f not in robot.fingers:
            continue
        a, b = finger_frame(reference, f), finger_frame(robot, f)
        if a is None or b is None:
            continue
        (b_ref, F_ref, l_ref), (b_rob, F_rob, l_rob) = a, b
        out[f] = ((l_rob / l_ref) * F_rob @ F_ref.T, b_ref, b_rob)
    return out


def subject_robot(robot: HandModel, reference: HandModel | None, L: Mapping[str, float] | None,
                  fingers: Sequence[str], per_finger: bool = False) -> tuple[HandModel, FrameMap]:
    """The robot scaled to a subject's finger lengths and the map reference frame → robot frame."""
    L = {f: v for f, v in (L or {}).items() if np.isfinite(v)}
    h = robot.scaled({f: v for f, v in L.items() if f in robot.fingers}) if L else robot
    if reference is None:
        return h, FrameMap(np.eye(3), np.zeros(3), 0.0)
    ref = reference.scaled({f: v for f, v in L.items() if f in reference.fingers}) if L else reference
    R, t, rms = open_hand_alignment(ref, h, fingers)
    same = reference.name == robot.name and not reference.meta.get("scale_factors") and not robot.meta.get("scale_factors")
    return h, FrameMap(R, t, rms, finger_alignment(ref, h, fingers) if per_finger and not same else {})


def retarget_frame(robot: HandModel, df, fingers: Sequence[str], targets: np.ndarray, *,
                   lengths: Mapping[str, Mapping[str, float]] | None = None, method: str = "dls", tol: float = 1e-3,
                   reference: HandModel | None = None, per_finger: bool = False,
                   progress: Callable[[int], None] | None = None, **kw):
    """Retarget rows of ``df`` (sorted by trial, frame) with fingertip ``targets`` (N, F, 3) onto ``robot``,
    per subject on the robot scaled to that subject's finger ``lengths`` (SPEC §5).  With a ``reference`` model
    (the hand whose frame the targets are in, e.g. human24) targets are first moved into the robot frame by the
    open-hand alignment — of the whole hand, or of each finger with ``per_finger`` (``finger_alignment``).
    Returns the output table (retarget schema columns + one column per robot joint)."""
    import pandas as pd

    N = len(df)
    targets = np.array(targets, float)
    self_align = {}
    q = np.zeros((N, robot.n_joints))
    ferr = np.full((N, len(fingers)), np.nan)
    iters = np.zeros(N, dtype=np.int64)
    man = {f: (np.full(N, np.nan), np.full(N, np.nan)) for f in fingers}
    subj = df["subject"].astype(str).to_numpy()
    seq = sequence_keys(df)
    for s in pd.unique(subj):
        rows = np.flatnonzero(subj == s)
        h, fmap = subject_robot(robot, reference, (lengths or {}).get(s), fingers, per_finger)
        targets[rows] = fmap.apply(targets[rows], fingers)
        self_align[str(s)] = fmap.rms
        T = targets[rows]
        ok = np.isfinite(T).all(axis=2).any(axis=1)  # rows without any target are left NaN; missing fingers are skipped
        sub = rows[ok]
        if sub.size:
            r = solve_sequence(h, targets[sub], fingers, None if seq is None else seq[sub], method=method, tol=tol,
                               progress=progress, **kw)
            q[sub], ferr[sub], iters[sub] = r.q, r.finger_err, r.iterations
            for f, (s1, s2) in finger_manipulability(h, r.q, fingers).items():
                man[f][0][sub], man[f][1][sub] = s1, s2
        if (~ok).any():
            q[rows[~ok]] = np.nan
            if progress:
                progress(int((~ok).sum()))
    out = build_output(df, robot, q, fingers, targets, ferr, iters, man, tol)
    out.attrs["alignment_rms_m"] = self_align
    return out


def build_output(df, robot: HandModel, q: np.ndarray, fingers: Sequence[str], targets: np.ndarray | None,
                 ferr: np.ndarray, iters: np.ndarray, man: Mapping[str, tuple[np.ndarray, np.ndarray]], tol: float):
    import pandas as pd

    N = len(df)
    out: dict[str, object] = {}
    for c in ID_COLUMNS:
        if c in df.columns:
            out[c] = df[c].to_numpy()
        else:
            out[c] = np.full(N, None, dtype=object) if c not in ("frame",) else np.full(N, np.nan)
    res = np.full(N, np.nan)
    valid = np.isfinite(ferr).any(axis=1) if ferr.size else np.zeros(N, bool)
    if valid.any():
        res[valid] = np.nanmax(ferr[valid], axis=1)
    out["residual_m"] = res
    out["reached"] = np.nan_to_num(res, nan=np.inf) < tol
    out["iterations"] = iters.astype(np.int64)
    for f in HUMAN_FINGERS_ORDER:
        i = list(fingers).index(f) if f in fingers else None
        out[f"{f}_err_m"] = ferr[:, i] if i is not None else np.full(N, np.nan)
        out[f"{f}_sigma1"] = man[f][0] if f in man else np.full(N, np.nan)
        out[f"{f}_sigma2"] = man[f][1] if f in man else np.full(N, np.nan)
        for a, k in zip("xyz", range(3)):
            out[f"{f}_target_{a}"] = targets[:, i, k] if (i is not None and targets is not None) else np.full(N, np.nan)
    for j, n in enumerate(robot.joint_names):
        out[n] = q[:, j]
    return pd.DataFrame(out)


HUMAN_FINGERS_ORDER = ("thumb", "index", "middle", "ring", "little")


def kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Rigid (R, t) minimising |R·src + t − dst| over corresponding points (n, 3); returns R, t, rms residual (m)."""
    cs, cd = src.mean(0), dst.mean(0)
    H = (src - cs).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    t = cd - R @ cs
    rms = float(np.sqrt(np.mean(np.sum((src @ R.T + t - dst) ** 2, axis=1))))
    return R, t, rms


def open_hand_alignment(reference: HandModel, robot: HandModel, fingers: Sequence[str]) -> tuple[np.ndarray, np.ndarray, float]:
    """Transform from the reference hand frame (the frame the fingertips are in, e.g. human24) to the robot hand
    frame: the reference open hand (all joints zero) is matched to the robot at zero (SPEC §5 open-hand
    calibration).  Fingertips of the shared fingers; finger bases too when fewer than three fingers are shared."""
    fs = [f for f in fingers if f in reference.fingers and f in robot.fingers]
    if reference.name == robot.name and not reference.meta.get("scale_factors") and not robot.meta.get("scale_factors"):
        return np.eye(3), np.zeros(3), 0.0
    tr = reference.fingertips(np.zeros((1, reference.n_joints)))[0]
    tb = robot.fingertips(np.zeros((1, robot.n_joints)))[0]
    src = [tr[reference.fingers.index(f)] for f in fs]
    dst = [tb[robot.fingers.index(f)] for f in fs]
    if len(fs) < 3:
        br, bb = reference.finger_bases(), robot.finger_bases()
        src += [br[f] for f in fs]
        dst += [bb[f] for f in fs]
    if len(src) < 3:
        return np.eye(3), np.zeros(3), float("nan")
    return kabsch(np.array(src), np.array(dst))
