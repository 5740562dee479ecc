"""Hand models: batched forward kinematics, Jacobians, scaling, couplings (files: ``handmodel_files``).

A hand model file (``schemas/hands/<name>.json``) lists the independent joint
variables (names, limits), one kinematic chain per finger (a base transform, then
standard-DH rows ``T = Rz(theta)·Tz(d)·Tx(a)·Rx(alpha)``, fixed rows allowed) and
couplings: a linear (affine) map from the independent variables to the chain
joints (DEXMART distal = medial, DIP = 2/3·PIP, mimic joints, one motor driving a
whole hand).  Lengths/angles in the file may be mm/deg (``"units"``); everything
in memory is SI (m, rad).

Internally every chain — from DH rows or from a URDF (``stages.urdf_hand``) — is
compiled into the same form: fixed 4×4 transforms interleaved with joints that
rotate about / slide along their local z axis.  FK then is a short sequence of
batched (n_frames, 3, 3) products, with no Python loop over frames.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any, Mapping

import numpy as np

from handpipe.schemas.errors import HandpipeError

HUMAN_FINGERS = ("thumb", "index", "middle", "ring", "little")
# a robot finger beyond the five human ones (modular6's sixth): it follows no human finger
EXTRA_FINGER = re.compile(r"^finger([6-9]|[1-9][0-9]+)$")
FINGER_NAMES = f"{', '.join(HUMAN_FINGERS)}; finger6, finger7, ... for a finger beyond the five, which follows no human finger"


def is_finger_name(name: object) -> bool:
    """A finger name a model may use: a human finger's (retargeting follows it by name) or an extra finger's."""
    return isinstance(name, str) and (name in HUMAN_FINGERS or EXTRA_FINGER.match(name) is not None)
_LENGTH = {"m": 1.0, "mm": 1e-3, "cm": 1e-2}
_ANGLE = {"rad": 1.0, "deg": math.pi / 180.0}


class HandModelError(HandpipeError):
    """A hand-model file does not match the expected structure (message names the field)."""


# --------------------------------------------------------------------------- transforms
def _terms(w: np.ndarray) -> tuple[tuple[int, float], ...]:
    """The nonzero entries (index, value) of a constant vector, for ``_combine``."""
    return tuple((int(j), float(w[j])) for j in np.flatnonzero(w))


def _combine(terms: tuple[tuple[int, float], ...], K: np.ndarray) -> np.ndarray:
    """Σ_j w_j·K[j] over the nonzero terms of w in order (a factor 1 not multiplied): exact the same bits as the
    product with the zeros included, for any number of columns of K."""
    if not terms:
        return np.zeros(K.shape[1:])
    j, v = terms[0]
    out = K[j].copy() if v == 1.0 else v * K[j]
    for j, v in terms[1:]:
        out += K[j] if v == 1.0 else v * K[j]
    return out


_LIN_TERMS: dict = {}


def lin(X: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``X @ M`` for a small constant matrix M (k, m) (couplings): products broadcast and summed along k in order,
    each row on its own — the same bits however many rows X has (BLAS does not promise that: it picks other
    kernels, with other rounding, for a few rows than for many)."""
    key = (M.shape, M.tobytes())
    cols = _LIN_TERMS.get(key)
    if cols is None:
        cols = _LIN_TERMS[key] = tuple(_terms(M[:, c]) for c in range(M.shape[1]))
        if len(_LIN_TERMS) > 4096:
            _LIN_TERMS.clear()
    # columns without terms stay zero (a finger's Jacobian over a solve's variables: most are another finger's)
    out = (np.zeros if any(not t for t in cols) else np.empty)(X.shape[:-1] + (M.shape[1],))
    Xt = np.moveaxis(X, -1, 0)
    for c, terms in enumerate(cols):
        if terms:
            out[..., c] = _combine(terms, Xt)
    return out


def rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    T = np.eye(4)
    if axis == "x":
        T[1:3, 1:3] = [[c, -s], [s, c]]
    elif axis == "y":
        T[0, 0], T[0, 2], T[2, 0], T[2, 2] = c, s, -s, c
    elif axis == "z":
        T[0:2, 0:2] = [[c, -s], [s, c]]
    else:
        raise ValueError(axis)
    return T


def trans(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def dh(alpha: float, a: float, theta: float, d: float) -> np.ndarray:
    """Standard DH: Rz(theta)·Tz(d)·Tx(a)·Rx(alpha)."""
    return rot("z", theta) @ trans(z=d) @ trans(x=a) @ rot("x", alpha)


def axis_to_z(axis: np.ndarray) -> np.ndarray:
    """A rotation R with R·ez = axis (unit), so a joint about ``axis`` is R·Rz(q)·Rᵀ."""
    z = np.asarray(axis, float)
    z = z / np.linalg.norm(z)
    if abs(z[2]) > 1 - 1e-12:
        return np.diag([1.0, np.sign(z[2]), np.sign(z[2])])
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


_EYE3 = np.eye(3)


def _to_T(K: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Column layout (3, 3, N) + (3, N) → homogeneous (N, 4, 4)."""
    N = p.shape[1]
    T = np.zeros((N, 4, 4))
    T[:, :3, :3] = K.transpose(2, 1, 0)
    T[:, :3, 3] = p.T
    T[:, 3, 3] = 1.0
    return T


# --------------------------------------------------------------------------- compiled chains
@dataclass(frozen=True)
class Step:
    """One element of a compiled chain: kind 'M' fixed transform, 'R' revolute about z, 'P' prismatic along z,
    'F' marks a link frame (for drawing)."""
    kind: str
    M: np.ndarray | None = None   # 4x4 for 'M'
    joint: int = -1               # index into the chain's joints for 'R'/'P'
    scalable: bool = True         # translations of 'M' scale with the finger (False for the palm/base part)

    def __post_init__(self) -> None:
        # precomputed for the FK loop: transposed rotation, translation, and which of the two is trivial
        if self.M is not None:
            object.__setattr__(self, "Rt", np.ascontiguousarray(self.M[:3, :3].T))
            object.__setattr__(self, "t", np.ascontiguousarray(self.M[:3, 3]))
            object.__setattr__(self, "rot_eye", bool(np.all(self.M[:3, :3] == np.eye(3))))
            object.__setattr__(self, "t_zero", bool(not np.any(self.M[:3, 3])))
            object.__setattr__(self, "t_terms", _terms(self.t))
            object.__setattr__(self, "R_terms", tuple(_terms(r) for r in self.Rt))


@dataclass(frozen=True)
class Chain:
    finger: str
    steps: tuple[Step, ...]
    joint_names: tuple[str, ...]      # chain joint names (may be coupled)
    C: np.ndarray                     # (n_chain, n_indep): chain joint = C @ q + c0
    c0: np.ndarray                    # (n_chain,)
    tip_link: str = ""

    @property
    def vars(self) -> np.ndarray:
        """Independent variables that move this finger."""
        return np.flatnonzero(np.any(self.C != 0, axis=0))

    @cached_property
    def fk_steps(self) -> tuple[Step, ...]:
        """``steps`` for FK without link frames: ``_fold_exact`` of them."""
        return _fold_exact(self.steps)


def _compile(steps: list[Step]) -> tuple[Step, ...]:
    """Fold consecutive fixed transforms (keeping frame marks and the base/scalable boundary)."""
    out: list[Step] = []
    for s in steps:
        if s.kind == "M" and out and out[-1].kind == "M" and out[-1].scalable == s.scalable:
            out[-1] = Step("M", out[-1].M @ s.M, scalable=s.scalable)
        else:
            out.append(s)
    return tuple(out)


def _signed_permutation(s: Step) -> np.ndarray | None:
    """(π, sign) of a fixed transform that only permutes axes with signs (a URDF joint axis turned onto z), or None:
    rows of its Rᵀ with one entry, exactly ±1, and no translation."""
    if s.kind != "M" or not s.t_zero or s.rot_eye or any(len(t) != 1 or abs(t[0][1]) != 1.0 for t in s.R_terms):
        return None
    return np.array([[t[0][0], t[0][1]] for t in s.R_terms])


def _fold_exact(steps: tuple[Step, ...]) -> tuple[Step, ...]:
    """The chain's steps without frame marks, a signed-permutation transform folded into the fixed transform next to
    it (the frame mark between them kept the two apart): one FK step less per joint of a URDF chain (~10-15 % of its
    FK), and the same bits — the folded step's terms are the other's, mapped through the permutation, in their own
    order.  The chain's first transform (its constant base) is left as it is."""
    out: list[Step] = []
    for s in steps:
        if s.kind == "F":
            continue
        prev = out[-1] if len(out) > 1 and out[-1].kind == "M" and s.kind == "M" else None
        pa_, pb = (_signed_permutation(prev), _signed_permutation(s)) if prev is not None else (None, None)
        if pa_ is not None:      # K_A[j] = s_j·K[π_j]: B's terms (j, v) become (π_j, s_j·v)
            f = Step("M", prev.M @ s.M, scalable=s.scalable)
            m = {j: (int(pa_[j, 0]), pa_[j, 1]) for j in range(3)}
            object.__setattr__(f, "t_terms", tuple((m[j][0], m[j][1] * v) for j, v in s.t_terms))
            object.__setattr__(f, "R_terms", tuple(tuple((m[j][0], m[j][1] * v) for j, v in r) for r in s.R_terms))
            out[-1] = f
        elif pb is not None:     # K_B[i] = s_i·K_A[π_i]: A's row π_i of terms, times s_i
            f = Step("M", prev.M @ s.M, scalable=prev.scalable)
            object.__setattr__(f, "R_terms", tuple(tuple((j, pb[i, 1] * v) for j, v in prev.R_terms[int(pb[i, 0])])
                                                   for i in range(3)))
            object.__setattr__(f, "t_terms", prev.t_terms)
            out[-1] = f
        else:
            out.append(s)
    return tuple(out)


# --------------------------------------------------------------------------- the model
@dataclass
class HandModel:
    name: str
    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    chains: tuple[Chain, ...]
    joint_types: tuple[str, ...] = ()          # 'revolute' | 'prismatic' per independent joint
    description: str = ""
    source: str = ""
    actuation: dict[str, Any] | None = None    # {"actuators": [...], "joints": [...], "matrix": ndarray}
    meta: dict[str, Any] = field(default_factory=dict)
    # the hand file's ``coupling_options``: name -> {independent joint: (row over joint_names, offset)}
    coupling_options: dict[str, dict[str, tuple[np.ndarray, float]]] = field(default_factory=dict)
    # set by ``with_couplings``: (joint names, E, e0) of the model it was coupled from, its q = E·q + e0
    uncoupled: tuple[tuple[str, ...], np.ndarray, np.ndarray] | None = None
    # derived data (IK seed tables); not copied by dataclasses.replace, so a scaled model starts empty
    _cache: dict[str, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    # -- basic queries ---------------------------------------------------------
    @property
    def fingers(self) -> tuple[str, ...]:
        return tuple(c.finger for c in self.chains)

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def chain(self, finger: str) -> Chain:
        for c in self.chains:
            if c.finger == finger:
                return c
        raise KeyError(f"hand {self.name!r} has no finger {finger!r}; fingers: {', '.join(self.fingers)}")

    def zero(self) -> np.ndarray:
        """All independent joints at zero, clipped into the limits."""
        return np.clip(np.zeros(self.n_joints), self.lower, self.upper)

    def mid(self) -> np.ndarray:
        return 0.5 * (self.lower + self.upper)

    def _q(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.ndim == 1:
            q = q[None, :]
        if q.ndim != 2 or q.shape[1] != self.n_joints:
            raise ValueError(f"hand {self.name!r}: expected q of shape (n_frames, {self.n_joints}), found {q.shape}")
        return q

    # -- kinematics --------------------------------------------------------------
    def _chain_fk(self, ch: Chain, q: np.ndarray, want_frames: bool = False, want_axes: bool = False):
        """Batched FK of one chain. Returns tip position (N,3) and optionally link frames and joint axes.

        Layout: the rotation is kept as its three columns over frames, K (3 columns, 3 rows, N), so a fixed
        transform is one BLAS product (3×3)·(3×3N) and a joint rotation updates two columns in place."""
        N = q.shape[0]
        qc = lin(q, ch.C.T) + ch.c0  # (N, n_chain)
        K = np.zeros((3, 3, N))
        K[0, 0] = K[1, 1] = K[2, 2] = 1.0
        p = np.zeros((3, N))
        frames = []
        m = len(ch.joint_names)
        axes = np.empty((m, 3, N)) if want_axes else None
        origins = np.empty((m, 3, N)) if want_axes else None
        kinds = ["R"] * m
        first = True
        for s in (ch.steps if want_frames else ch.fk_steps):
            if s.kind == "M":
                if first:  # the constant base: no batched product
                    K[:] = s.Rt[:, :, None]
                    p[:] = s.t[:, None]
                else:
                    # the 3x3 products broadcast and summed in order, not BLAS: BLAS picks other kernels (other
                    # rounding) for a few frames than for many, and a frame's result must not depend on how
                    # many frames share the call (a piece of a table, the frames still iterating)
                    if not s.t_zero:
                        p += _combine(s.t_terms, K)
                    if not s.rot_eye:
                        Kn = np.empty_like(K)
                        for i, terms in enumerate(s.R_terms):
                            Kn[i] = _combine(terms, K)
                        K = Kn
                first = False
            elif s.kind == "R":
                first = False
                if want_axes:
                    axes[s.joint] = K[2]
                    origins[s.joint] = p
                th = qc[:, s.joint]
                c, sn = np.cos(th), np.sin(th)
                x = K[0].copy()
                K[0] *= c
                K[0] += sn * K[1]
                K[1] *= c
                K[1] -= sn * x
            elif s.kind == "P":
                first = False
                kinds[s.joint] = "P"
                if want_axes:
                    axes[s.joint] = K[2]
                    origins[s.joint] = p
                p = p + qc[:, s.joint] * K[2]
            elif s.kind == "F" and want_frames:
                frames.append(_to_T(K, p))
        if want_frames:
            frames.append(_to_T(K, p))
        return p.T, frames, axes, origins, kinds

    def _chain_fk_jac(self, ch: Chain, q: np.ndarray, cols: np.ndarray | None = None):
        """Tip position (N,3) and translational Jacobian (N,3,len(cols)) w.r.t. independent joints ``cols``."""
        p, _, ax, org, kinds = self._chain_fk(ch, q, want_axes=True)
        d = p.T[None] - org  # (m, 3, N): joint origin → tip
        Jc = np.empty((3, len(kinds), q.shape[0]))
        # z × d for every joint at once (revolute); prismatic columns are the axes themselves
        Jc[0] = ax[:, 1] * d[:, 2] - ax[:, 2] * d[:, 1]
        Jc[1] = ax[:, 2] * d[:, 0] - ax[:, 0] * d[:, 2]
        Jc[2] = ax[:, 0] * d[:, 1] - ax[:, 1] * d[:, 0]
        for k, kind in enumerate(kinds):
            if kind == "P":
                Jc[:, k] = ax[k]
        C = ch.C if cols is None else ch.C[:, cols]
        J = np.ascontiguousarray(Jc.transpose(2, 0, 1))  # (N, 3, m)
        return p, lin(J, C)  # chain rule through the couplings

    def fingertips(self, q) -> np.ndarray:
        """q (n_frames, n_joints) rad → fingertip positions (n_frames, n_fingers, 3) m in the hand frame."""
        q = self._q(q)
        return np.stack([self._chain_fk(ch, q)[0] for ch in self.chains], axis=1)

    def link_frames(self, q) -> dict[str, np.ndarray]:
        """finger → (n_frames, n_links+1, 4, 4) transforms from the finger base to the tip (hand frame)."""
        q = self._q(q)
        return {ch.finger: np.stack(self._chain_fk(ch, q, want_frames=True)[1], axis=1) for ch in self.chains}

    def jacobians(self, q) -> np.ndarray:
        """(n_frames, n_fingers, 3, n_joints) translational fingertip Jacobians w.r.t. the independent joints."""
        q = self._q(q)
        return np.stack([self._chain_fk_jac(ch, q)[1] for ch in self.chains], axis=1)

    def chain_joints(self, q) -> dict[str, np.ndarray]:
        """Values of every chain joint (coupled ones included): name → (n_frames,)."""
        q = self._q(q)
        out: dict[str, np.ndarray] = {}
        for ch in self.chains:
            qc = q @ ch.C.T + ch.c0
            for i, n in enumerate(ch.joint_names):
                out.setdefault(n, qc[:, i])
        return out

    # -- sizes and scaling ---------------------------------------------------------
    def _base_origin(self, ch: Chain, q: np.ndarray) -> np.ndarray:
        """Origin of the finger's own (scalable) part: where the palm/base transform ends."""
        sub = []
        for s in ch.steps:
            if s.kind == "F":
                continue
            if s.kind == "M" and not s.scalable:
                sub.append(s)
            else:
                break
        T = np.eye(4)
        for s in sub:
            T = T @ s.M
        return np.broadcast_to(T[:3, 3], (q.shape[0], 3))

    def finger_bases(self) -> dict[str, np.ndarray]:
        q = self.zero()[None] * 0
        return {ch.finger: self._base_origin(ch, q)[0].copy() for ch in self.chains}

    def finger_lengths(self, q=None) -> dict[str, float]:
        """finger → metres from the finger base to the tip with all joints at zero (or at ``q``)."""
        q = np.zeros((1, self.n_joints)) if q is None else self._q(q)[:1]
        out = {}
        for ch in self.chains:
            tip = self._chain_fk(ch, q)[0][0]
            out[ch.finger] = float(np.linalg.norm(tip - self._base_origin(ch, q)[0]))
        return out

    def scaled(self, lengths: Mapping[str, float] | None = None, factors: Mapping[str, float] | None = None) -> "HandModel":
        """A copy with each finger's linear parameters (the DH a, d of its chain) multiplied by
        target length / model length (Ficuciello et al.).  Pass ``lengths`` (m) or direct ``factors``."""
        lengths = dict(lengths or {})
        factors = dict(factors or {})
        unknown = (set(lengths) | set(factors)) - set(self.fingers)
        if unknown:
            raise HandModelError(f"hand {self.name!r}: cannot scale unknown finger(s) {sorted(unknown)}; fingers: {', '.join(self.fingers)}")
        own = self.finger_lengths()
        for f, L in lengths.items():
            if not (np.isfinite(L) and L > 0):
                raise HandModelError(f"hand {self.name!r}: finger length of {f!r} must be a positive number of metres, found {L!r}")
            if own[f] <= 0:
                raise HandModelError(f"hand {self.name!r}: finger {f!r} has zero length at q=0 and cannot be scaled to a length")
            factors[f] = float(L) / own[f]
        chains = []
        for ch in self.chains:
            k = factors.get(ch.finger, 1.0)
            if k == 1.0:
                chains.append(ch)
                continue
            steps = []
            for s in ch.steps:
                if s.kind == "M" and s.scalable:
                    M = s.M.copy()
                    M[:3, 3] *= k
                    steps.append(Step("M", M, scalable=True))
                else:
                    steps.append(s)
            chains.append(replace(ch, steps=tuple(steps)))
        out = replace(self, chains=tuple(chains), meta={**self.meta, "scale_factors": {f: factors.get(f, 1.0) for f in self.fingers}})
        return out

    def with_joint_limits(self, lower=None, upper=None) -> "HandModel":
        return replace(self, lower=np.asarray(self.lower if lower is None else lower, float).copy(),
                       upper=np.asarray(self.upper if upper is None else upper, float).copy())

    def with_couplings(self, option: str) -> "HandModel":
        """A copy in which the joints of the hand file's coupling option ``option`` follow their couplings
        (e.g. human24's ``dip_pip``: DIP = 2/3·PIP) and are no longer independent variables.  Its solutions map
        back to this model's joints with ``full_q``; cached, so the IK seed tables of the copy are built once."""
        key = f"coupled:{option}"
        if key in self._cache:
            return self._cache[key]
        if option not in self.coupling_options:
            raise HandModelError(f"hand {self.name!r}: no coupling option {option!r} in its hand file; "
                                 f"options: {', '.join(self.coupling_options) or 'none'}")
        rows = self.coupling_options[option]
        keep = [j for j, n in enumerate(self.joint_names) if n not in rows]
        E = np.zeros((self.n_joints, len(keep)))
        E[keep, np.arange(len(keep))] = 1.0
        e0 = np.zeros(self.n_joints)
        for n, (row, off) in rows.items():
            E[self.joint_names.index(n)] = row[keep]
            e0[self.joint_names.index(n)] = off
        chains = tuple(replace(ch, C=ch.C @ E, c0=ch.c0 + ch.C @ e0) for ch in self.chains)
        out = replace(self, joint_names=tuple(self.joint_names[j] for j in keep), lower=self.lower[keep].copy(),
                      upper=self.upper[keep].copy(), chains=chains,
                      joint_types=tuple(self.joint_types[j] for j in keep) if self.joint_types else (),
                      coupling_options={}, uncoupled=(self.joint_names, E, e0),
                      meta={**self.meta, "coupling_option": option})
        self._cache[key] = out
        return out

    def full_q(self, q) -> np.ndarray:
        """Joint values (n_frames, n) of the model this one was coupled from (``with_couplings``); q itself if not coupled."""
        q = self._q(q)
        if self.uncoupled is None:
            return q
        _, E, e0 = self.uncoupled
        return q @ E.T + e0

    # -- sampling / checks ------------------------------------------------------------
    def random_q(self, n: int, rng: np.random.Generator | int | None = 0, margin: float = 0.0) -> np.ndarray:
        """Uniform random in-limit configurations (``margin`` is a fraction of each range kept off the limits)."""
        rng = np.random.default_rng(rng)
        lo = self.lower + margin * (self.upper - self.lower)
        hi = self.upper - margin * (self.upper - self.lower)
        return lo + rng.random((n, self.n_joints)) * (hi - lo)

    def random_path(self, n: int, keys: int = 40, rng: np.random.Generator | int | None = 0) -> np.ndarray:
        """A smooth in-limit trajectory (n, n_joints): ``n`` frames evenly along the piecewise-linear path through
        ``keys`` uniform random configurations (``random_q``) — test and benchmark motion with known truth."""
        K = self.random_q(keys, rng)
        s = np.linspace(0, keys - 1, n)
        i0 = np.minimum(np.floor(s).astype(int), keys - 2)
        w = (s - i0)[:, None]
        return K[i0] * (1 - w) + K[i0 + 1] * w

    def check(self) -> list[str]:
        """Sanity checks of a loaded model; returns a list of problems (empty when fine)."""
        problems = []
        bad = np.flatnonzero(self.lower > self.upper)
        for i in bad:
            problems.append(f"joint {self.joint_names[i]}: lower {self.lower[i]:.4g} > upper {self.upper[i]:.4g}")
        for ch in self.chains:
            if not len(ch.vars):
                problems.append(f"finger {ch.finger}: no independent joint moves it")
        # Jacobian against finite differences at a random in-limit pose
        q = self.random_q(3, 1, margin=0.05)
        J = self.jacobians(q)
        eps = 1e-6
        Jn = np.empty_like(J)
        for j in range(self.n_joints):
            dq = np.zeros(self.n_joints)
            dq[j] = eps
            Jn[:, :, :, j] = (self.fingertips(q + dq) - self.fingertips(q - dq)) / (2 * eps)
        err = float(np.max(np.abs(J - Jn))) if J.size else 0.0
        if err > 1e-6:
            problems.append(f"analytic Jacobian differs from finite differences by {err:.3g} m/rad")
        if not np.all(np.isfinite(self.fingertips(q))):
            problems.append("forward kinematics gives non-finite fingertips")
        return problems

    def idle_joints(self) -> list[str]:
        """Joints that move no fingertip (e.g. a URDF distal joint whose child link is the fingertip link itself):
        retargeting cannot determine them and leaves them at their start value."""
        J = self.jacobians(self.random_q(8, 3, margin=0.05))
        return [n for j, n in enumerate(self.joint_names) if np.abs(J[..., j]).max() < 1e-9]

    def summary(self) -> dict[str, Any]:
        tips0 = self.fingertips(np.zeros((1, self.n_joints)))[0]
        return {
            "name": self.name, "description": self.description, "source": self.source,
            "joints": [{"name": n, "type": (self.joint_types[i] if self.joint_types else "revolute"),
                        "lower": float(self.lower[i]), "upper": float(self.upper[i])} for i, n in enumerate(self.joint_names)],
            "fingers": {ch.finger: {"joints": [self.joint_names[i] for i in ch.vars], "chain_joints": list(ch.joint_names),
                                    "tip_link": ch.tip_link, "tip_at_zero_m": tips0[k].tolist()}
                        for k, ch in enumerate(self.chains)},
            "finger_lengths_m": self.finger_lengths(),
            "idle_joints": self.idle_joints(),
            "actuation": None if self.actuation is None else {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.actuation.items()},
        }


# --------------------------------------------------------------------------- manipulability
def manipulability(J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """σ1 = 1/cond(J) = s_min/s_max and σ2 = sqrt(det(J·Jᵀ)) for stacked Jacobians (..., 3, n) (the DexCo paper).
    With fewer than 3 independent columns the finger cannot move in every direction: σ1 = σ2 = 0."""
    J = np.asarray(J, float)
    m, n = J.shape[-2:]
    if n < m:
        z = np.zeros(J.shape[:-2])
        return z, z
    if m == 3 and n <= 6:
        return _manipulability3(J)
    s = np.linalg.svd(J, compute_uv=False)
    smax = s[..., 0]
    s1 = np.where(smax > 0, s[..., m - 1] / np.where(smax > 0, smax, 1.0), 0.0)
    s2 = np.prod(s[..., :m], axis=-1)  # sqrt(det(JJᵀ)) = product of the singular values
    return s1, s2


def _manipulability3(J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``manipulability`` of (..., 3, n) Jacobians, 3 <= n <= 6, in closed form: a batched SVD costs 2.5 µs per
    3 × 4 matrix (25 ms per finger of 10,000 frames, retargeting's largest cost after the solve), this ~0.3 µs.
    det(JJᵀ) by Cauchy–Binet (the sum of the squared 3 × 3 minors of J: no cancellation where J is near rank 2),
    the largest eigenvalue λ1 of JJᵀ by the trigonometric formula of symmetric 3 × 3 matrices, the other two from
    their sum tr − λ1 and product det/λ1 (so the smallest keeps the relative accuracy of det)."""
    from itertools import combinations

    c = [J[..., :, k] for k in range(J.shape[-1])]
    det = np.zeros(J.shape[:-2])
    for a, b, d in combinations(range(len(c)), 3):
        x, y, z = c[a], c[b], c[d]
        m3 = (x[..., 0] * (y[..., 1] * z[..., 2] - y[..., 2] * z[..., 1])
              - x[..., 1] * (y[..., 0] * z[..., 2] - y[..., 2] * z[..., 0])
              + x[..., 2] * (y[..., 0] * z[..., 1] - y[..., 1] * z[..., 0]))
        det += m3 * m3
    G = J @ np.swapaxes(J, -1, -2)
    g00, g11, g22, g01, g02, g12 = (G[..., 0, 0], G[..., 1, 1], G[..., 2, 2], G[..., 0, 1], G[..., 0, 2],
                                    G[..., 1, 2])
    tr = g00 + g11 + g22
    q = tr / 3.0
    p2 = (g00 - q) ** 2 + (g11 - q) ** 2 + (g22 - q) ** 2 + 2.0 * (g01 * g01 + g02 * g02 + g12 * g12)
    p = np.sqrt(p2 / 6.0)
    ps = np.where(p > 0, p, 1.0)
    b00, b11, b22 = (g00 - q) / ps, (g11 - q) / ps, (g22 - q) / ps
    b01, b02, b12 = g01 / ps, g02 / ps, g12 / ps
    r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
    lam1 = q + 2.0 * p * np.cos(np.arccos(np.clip(r, -1.0, 1.0)) / 3.0)
    ok = lam1 > 0
    l1 = np.where(ok, lam1, 1.0)
    rest, prod = np.maximum(tr - lam1, 0.0), det / l1        # λ2 + λ3, λ2·λ3
    lam2 = 0.5 * (rest + np.sqrt(np.maximum(rest * rest - 4.0 * prod, 0.0)))
    lam3 = np.where(lam2 > 0, prod / np.where(lam2 > 0, lam2, 1.0), 0.0)
    s1 = np.where(ok, np.sqrt(np.clip(lam3 / l1, 0.0, 1.0)), 0.0)
    return s1, np.sqrt(det)


# the model-file loader lives in handmodel_files (validation, units, shipped names); re-exported here
# because every caller knows load_hand from this module
from .handmodel_files import hand_from_dict, list_hands, list_joint_maps, load_hand  # noqa: E402,F401
