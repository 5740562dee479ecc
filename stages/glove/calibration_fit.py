"""Per-subject glove calibration fitted from camera fingertips (after Ficuciello et al.'s vision-based
measurement of the hand: the camera is a second, independent sensor of the same fingers).

Model, per subject and glove sensor i (``ŝ_i``: the angle the prior calibration gives)::

    s_i = gain_i · ŝ_i + offset_i          q = A · s          tips = FK_subject(q)

with ``A`` the sensor -> human24 mapping and ``FK_subject`` the human24 model scaled to the
subject's finger lengths.  ``GloveCalibrationFit.fit`` minimises, over the gains and offsets of
the sensors that move a fingertip, the robust (soft-L1, scale ``f_scale`` m) distance between
FK fingertips and camera fingertips in the hand frame, plus a Gaussian prior toward the prior
calibration (gain 1 ± ``prior_gain_sd``, offset 0 ± ``prior_offset_sd``) expressed in units of
the camera's noise ``f_scale``.  Fitted with them, as nuisances, because the camera's hand frame and the
finger lengths both come from one open-hand frame: a small rigid correction of the camera's hand frame
(± ``frame_rotation_sd``, ± ``frame_translation_sd``) and a factor on each finger length (± ``length_sd``).
The Jacobian is analytic: ``∂tips/∂gain_i = J_FK·A[:, i]·ŝ_i``, ``∂tips/∂offset_i = J_FK·A[:, i]``.

Observability.  Sensors that never move a fingertip in the hand frame (wrist pitch and yaw) keep the
prior exactly (gain 1, offset 0).  All others are fitted together (the MAP estimate); a sensor is
*observed* when the data determine it to the precision a glove calibration needs: standard
errors (from the data and the nuisances' priors, not the regularisation toward the prior calibration) at most
``max_gain_se`` (1 %) and ``max_offset_se`` (0.35°), three of which fit inside 3 % and 1°.  The rest (moved too little, or always together with another sensor, like PIP and DIP in most
grasps) are listed with their standard errors; their estimates stay regularised toward the prior.

``compose(prior, gain, offset)`` writes the fitted correction into the prior calibration's own
model, so ``handpipe ingest glove --calibration`` reads the result like any calibration.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from handpipe.schemas.errors import InputError

from .calibration import _UNITS, Calibration, GainOffsetCalibration, MatrixCalibration, PointMapCalibration


@dataclass
class GloveCalibrationFit:
    """sklearn-style: settings here, ``fit`` returns self, learned state ends in ``_``."""

    prior_gain_sd: float = 0.2
    prior_offset_sd: float = float(np.deg2rad(10.0))
    f_scale: float = 0.004          # m: camera fingertip noise scale of the robust loss
    max_nfev: int = 100
    frame_rotation_sd: float = float(np.deg2rad(5.0))  # prior s.d. of the camera hand frame's rotation error ...
    frame_translation_sd: float = 0.01                 # ... and translation (m): the panel mount is fitted once
    length_sd: float = 0.03                            # prior s.d. of the measured finger lengths (relative)
    min_motion: float = float(np.deg2rad(2.0))      # rad: s.d. of a sensor's angle below which it is not fitted
    max_gain_se: float = 0.01                       # observed: gain known to ±1 % (1 s.e.) ...
    max_offset_se: float = float(np.deg2rad(0.35))  # ... and offset to ±0.35°: 3 s.e. inside 3 % and 1°
    points: str = "fingertips"                      # what the camera gives: "fingertips" (F tips) or "keypoints21"
    se_block_s: float = 3.0                         # s: camera errors last this long (s.e. from blocks of it)

    gain_: np.ndarray = field(default=None, repr=False)
    offset_: np.ndarray = field(default=None, repr=False)
    gain_se_: np.ndarray = field(default=None, repr=False)
    offset_se_: np.ndarray = field(default=None, repr=False)
    observed_: np.ndarray = field(default=None, repr=False)
    reasons_: list = field(default=None, repr=False)
    frame_correction_: np.ndarray = field(default=None, repr=False)   # rotation vector (rad), translation (m)
    length_factors_: dict = field(default=None, repr=False)           # finger -> refined length / measured length
    error_before_: float = float("nan")
    error_after_: float = float("nan")
    n_frames_: int = 0

    def fit(self, sensors_prior: np.ndarray, tips_camera: np.ndarray, model, mapping: np.ndarray,
            sensors: tuple[str, ...], fit_mask: np.ndarray | None = None,
            times: np.ndarray | None = None) -> "GloveCalibrationFit":
        """``sensors_prior`` (n, S) rad at the camera frames; ``tips_camera`` (n, P, 3) m, hand frame, NaN when
        missing: P = the model's fingertips, or with ``points="keypoints21"`` the 20 keypoints after the wrist
        (``point_names``); ``mapping`` (≥ 24, S): its first 24 rows give the human24 joints.
        ``fit_mask`` (S,) bool: sensors allowed to change (default all); the others keep the prior.
        ``times`` (n,) s: the camera frames' times; the standard errors then allow the camera's errors to persist for
        ``se_block_s`` (without times every frame's errors are taken as independent of the others')."""
        s_hat = np.asarray(sensors_prior, float)
        tips = np.asarray(tips_camera, float)
        A = np.asarray(mapping, float)[:24]
        S = s_hat.shape[1]
        if self.points not in ("fingertips", "keypoints21"):
            raise InputError(f"glove calibration: expected points 'fingertips' or 'keypoints21', found {self.points!r}")
        P = len(point_names(model, self.points))
        if tips.ndim != 3 or tips.shape[1:] != (P, 3):
            raise InputError(f"glove calibration: expected camera points of shape (n, {P}, 3) for {self.points}, found {tips.shape}")
        if len(s_hat) != len(tips):
            raise InputError(f"glove calibration: expected one glove sample per camera frame, found {len(s_hat)} and {len(tips)}")
        rows = np.isfinite(s_hat).all(axis=1) & np.isfinite(tips).any(axis=(1, 2))
        if times is not None:
            times = np.asarray(times, float)
            if times.shape != (len(rows),):
                raise InputError(f"glove calibration: expected one camera time per frame ({len(rows)}), found shape {times.shape}")
            rows &= np.isfinite(times)   # a frame without a time has no glove sample either (NaN after pairing)
            times = times[rows]
        s_hat, tips = s_hat[rows], tips[rows]
        self.n_frames_ = int(len(s_hat))
        valid = np.isfinite(tips).all(axis=2)                       # (n, F)
        self.gain_, self.offset_ = np.ones(S), np.zeros(S)
        self.gain_se_, self.offset_se_ = np.full(S, np.nan), np.full(S, np.nan)
        self.observed_ = np.zeros(S, dtype=bool)
        self.reasons_ = [""] * S
        moves_tips = np.abs(A).sum(axis=0) > 0
        for i in np.flatnonzero(~moves_tips):
            self.reasons_[i] = "does not move a fingertip in the hand frame (the hand frame follows the wrist)"
        if self.n_frames_ == 0:
            self.reasons_ = [r or "no camera frame with fingertips paired with the glove" for r in self.reasons_]
            return self
        self.error_before_ = _median_tip_error(model, s_hat @ A.T, tips, valid, self.points)
        spread = np.std(s_hat, axis=0)
        cand = np.flatnonzero(moves_tips & (np.ones(S, bool) if fit_mask is None else np.asarray(fit_mask, bool)))
        for i in cand[spread[cand] < self.min_motion]:   # a still sensor: gain and offset cannot be told apart
            self.reasons_[i] = f"too little motion (s.d. {np.rad2deg(spread[i]):.2f}° < {np.rad2deg(self.min_motion):.1f}°): not fitted"
        cand = cand[spread[cand] >= self.min_motion]
        if len(cand):
            # one MAP fit of every sensor that moves a fingertip: weakly determined directions stay near the prior
            # instead of being forced onto it (which would bias the sensors they are coupled with)
            blocks = (np.arange(len(s_hat)) if times is None else
                      np.unique(np.floor((times - times.min()) / self.se_block_s), return_inverse=True)[1].ravel())
            g, o, gse, ose = self._solve(s_hat, tips, valid, model, A, cand, blocks)
            self.gain_[cand], self.offset_[cand] = g, o
            self.gain_se_[cand], self.offset_se_[cand] = gse, ose
            ok = (gse <= self.max_gain_se) & (ose <= self.max_offset_se)
            self.observed_[cand[ok]] = True
            for j, i in enumerate(cand):
                if not ok[j]:
                    self.reasons_[i] = (f"weakly observed (moves with other sensors): s.e. from the data: gain {gse[j]:.3f}, offset {np.rad2deg(ose[j]):.2f}°; "
                                        "regularised toward the prior")
        self.error_after_ = _median_tip_error(model, self.apply(s_hat) @ A.T, tips, valid, self.points)
        return self

    def apply(self, sensors_prior: np.ndarray) -> np.ndarray:
        return np.asarray(sensors_prior, float) * self.gain_ + self.offset_

    def _solve(self, s_hat, tips, valid, model, A, cand, blocks):
        n, P = valid.shape
        F = len(model.fingers)
        k = len(cand)
        pfinger = np.array([model.fingers.index(f) for f in _point_fingers(model, self.points)])
        sig = self.f_scale   # the prior's rows are in the data's units: prior s.d. <-> camera noise scale
        Ac = A[:, cand]

        from scipy.spatial.transform import Rotation

        def params(x):
            g = np.ones(s_hat.shape[1])
            o = np.zeros(s_hat.shape[1])
            g[cand], o[cand] = x[:k], x[k:2 * k]
            return g, o, Rotation.from_rotvec(x[2 * k:2 * k + 3]).as_matrix(), x[2 * k + 3:2 * k + 6], x[2 * k + 6:]

        fingers = model.fingers
        prior_sd = np.concatenate([np.full(k, self.prior_gain_sd), np.full(k, self.prior_offset_sd),
                                   np.full(3, self.frame_rotation_sd), np.full(3, self.frame_translation_sd),
                                   np.full(F, self.length_sd)])
        x_prior = np.concatenate([np.ones(k), np.zeros(k + 6), np.ones(F)])
        cache: dict = {}

        def hand(ks):   # the subject model with its finger lengths refined by the factors ks
            key = tuple(np.round(ks, 12))
            if key not in cache:
                cache.clear()
                cache[key] = _points_model(model.scaled(factors=dict(zip(fingers, ks))), self.points)
            return cache[key]

        per_frame = self.points == "keypoints21"   # keypoints: each frame's points aligned rigidly onto the model's

        def camera(x, model_pts):
            g, o, R, tr, ks = params(x)
            cam = tips @ R.T + tr                                     # the camera's hand frame, corrected
            return align_frames(cam, model_pts, valid) if per_frame else cam

        def fun(x):
            g, o, R, tr, ks = params(x)
            q = (s_hat * g + o) @ A.T
            mp = hand(ks).fingertips(q)
            r = (mp - camera(x, mp))[valid].ravel()
            return np.concatenate([np.nan_to_num(r), (x - x_prior) / prior_sd * sig])

        def jac(x):
            g, o, R, tr, ks = params(x)
            q = (s_hat * g + o) @ A.T
            h = hand(ks)
            J = h.jacobians(q)                                       # (n, P, 3, 24)
            bases = h.finger_bases()
            base = np.array([bases[ch.finger] for ch in h.chains])
            pts = h.fingertips(q)
            Jk = np.zeros((n, P, 3, F))      # a finger's length factor scales its points about the finger's base
            for p_, f in enumerate(pfinger):
                Jk[:, p_, :, f] = (pts[:, p_] - base[p_]) / ks[f]
            JA = np.einsum("nfcj,ji->nfci", J, Ac)                   # (n, P, 3, k)
            Jg = JA * s_hat[:, None, None, cand]
            p = (tips @ R.T)[valid]                                  # (m, 3): d(R p)/dω ≈ −[R p]×, so −d/dω = [R p]×
            cross = np.zeros((len(p), 3, 3))
            cross[:, 0, 1], cross[:, 0, 2] = -p[:, 2], p[:, 1]
            cross[:, 1, 0], cross[:, 1, 2] = p[:, 2], -p[:, 0]
            cross[:, 2, 0], cross[:, 2, 1] = -p[:, 1], p[:, 0]
            Jt = np.broadcast_to(-np.eye(3), (len(p), 3, 3))
            if per_frame:   # what a per-frame rigid motion of the camera points absorbs is not information
                Jfull = np.zeros((n, P, 3, 2 * k + 6 + F))
                Jfull[valid] = np.concatenate([Jg[valid], JA[valid], cross, Jt, Jk[valid]], axis=2)
                Jd = _project_out_rigid(Jfull, camera(x, pts), valid)[valid].reshape(-1, 2 * k + 6 + F)
            else:
                Jd = np.concatenate([Jg[valid], JA[valid], cross, Jt, Jk[valid]], axis=2).reshape(-1, 2 * k + 6 + F)
            return np.vstack([Jd, np.diag(sig / prior_sd)])

        x_scale = np.concatenate([np.full(k, 0.05), np.full(k, np.deg2rad(2.0)), np.full(3, 0.02), np.full(3, 0.002),
                                  np.full(F, 0.01)])
        x_hat = robust_lm(fun, jac, x_prior.copy(), self.f_scale, x_scale, self.max_nfev)
        self.frame_correction_ = x_hat[2 * k:2 * k + 6]
        self.length_factors_ = dict(zip(fingers, x_hat[2 * k + 6:].tolist()))
        r = fun(x_hat)[: int(valid.sum()) * 3]
        s = 1.4826 * np.median(np.abs(r - np.median(r))) if len(r) else sig   # robust noise level of the data rows
        Jd = jac(x_hat)
        # Observability is what the data determine: data rows at the measured noise, the nuisances' priors (physical:
        # the panel mount, the measured lengths) as specified, but NOT the regularisation toward the prior calibration,
        # which would hide that a sensor's estimate leans on the prior (directly, or through a sensor it moves with).
        nd = len(r)
        W = np.ones(len(Jd))
        W[:nd] = (sig / max(s, 1e-6)) ** 2
        W[nd:nd + 2 * k] = 0.0
        H = (Jd * W[:, None]).T @ Jd
        H = H + np.eye(len(H)) * 1e-12 * max(float(np.trace(H)), 1e-300)   # a data-free direction: a huge s.e., not a crash
        try:
            Hi = np.linalg.inv(H) * sig ** 2        # the covariance if every data row's error were independent
            # The camera's fingertip errors are not: they depend on the posture (occlusion of the tip marker, the
            # thimble seen from the side), so a posture held or moved through slowly keeps its error, and on a
            # simulated protocol the residuals stay correlated (0.2-0.5) over 3 s.  The i.i.d. s.e. is then too small
            # (one sensor 1.8° off at 11 s.e.).  Cluster-robust (sandwich) covariance over blocks of se_block_s:
            # each block's score J_bᵀ r_b (Liang & Zeger 1986), the nuisances' priors as independent pseudo-
            # observations; the larger of the two variances is kept.
            frame = np.repeat(np.nonzero(valid)[0], 3)[:nd]
            G = np.zeros((int(blocks.max()) + 1, Jd.shape[1]))
            np.add.at(G, blocks[frame], Jd[:nd] * (W[:nd] * r)[:, None] / sig ** 2)
            Jp = Jd[nd:] * np.sqrt(W[nd:])[:, None] / sig
            sandwich = Hi @ (G.T @ G + Jp.T @ Jp) @ Hi
            cov = np.maximum(np.diag(Hi), np.diag(sandwich))
            se = np.sqrt(np.clip(cov, 0, None))
        except np.linalg.LinAlgError:
            se = np.full(len(x_hat), np.inf)
        return x_hat[:k], x_hat[k:2 * k], se[:k], se[k:2 * k]


def align_frames(cam: np.ndarray, model_pts: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Each frame's camera points (n, P, 3) moved by the rigid motion (Kabsch) that best fits them onto the model's
    points of that frame; frames with fewer than 3 valid points are left as they are."""
    from handpipe.stages.rigid import kabsch

    w = valid.astype(float)
    ok = valid.sum(axis=1) >= 3
    out = cam.copy()
    if ok.any():
        R, t, _ = kabsch(np.nan_to_num(cam[ok]), model_pts[ok], w[ok])
        out[ok] = np.einsum("nij,nkj->nki", R, cam[ok]) + t[:, None, :]
    return out


def _project_out_rigid(J: np.ndarray, pts: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """J (n, P, 3, m) with, per frame, the span of the rigid motions of the points ``pts`` (n, P, 3) over the valid
    points removed (variable projection of a per-frame rigid alignment: Golub & Pereyra)."""
    n, P = valid.shape
    p = np.where(valid[..., None], np.nan_to_num(pts), 0.0)
    B = np.zeros((n, P, 3, 6))
    B[:, :, :, :3] = np.eye(3)
    B[:, :, 0, 4], B[:, :, 0, 5] = p[:, :, 2], -p[:, :, 1]      # ω × p, columns ω_x, ω_y, ω_z
    B[:, :, 1, 3], B[:, :, 1, 5] = -p[:, :, 2], p[:, :, 0]
    B[:, :, 2, 3], B[:, :, 2, 4] = p[:, :, 1], -p[:, :, 0]
    B = B * valid[:, :, None, None]
    Bf, Jf = B.reshape(n, 3 * P, 6), J.reshape(n, 3 * P, -1) * np.repeat(valid, 3, axis=1)[:, :, None]
    G = np.linalg.pinv(np.einsum("nri,nrj->nij", Bf, Bf))
    coef = np.einsum("nij,nrj,nrm->nim", G, Bf, Jf)
    return (Jf - np.einsum("nri,nim->nrm", Bf, coef)).reshape(J.shape)


def robust_lm(fun, jac, x0: np.ndarray, f_scale: float, x_scale: np.ndarray, max_iter: int = 100,
              rtol: float = 1e-9) -> np.ndarray:
    """Minimise ``Σ f²·2(√(1 + (r/f)²) − 1)`` (soft-L1, as ``scipy.optimize.least_squares(loss="soft_l1")``) over
    ``x`` by Levenberg–Marquardt on the reweighted normal equations: each step solves
    ``(JᵀWJ + λ·diag(1/x_scale²)) δ = −JᵀW r`` with ``W = 1/√(1 + (r/f)²)``.

    Why not scipy's trust-region solver: it takes an SVD of the whole Jacobian (frames × points × 3 rows) every
    step, which was 80 % of the fit; the normal equations are the size of the parameters (a few dozen)."""
    f2 = f_scale ** 2

    def cost(r):
        return float(np.sum(f2 * (np.sqrt(1.0 + r * r / f2) - 1.0)))

    x = np.asarray(x0, float).copy()
    r = fun(x)
    c = cost(r)
    D = 1.0 / np.asarray(x_scale, float) ** 2
    lam = 1e-3
    for _ in range(max_iter):
        J = jac(x)
        w = 1.0 / np.sqrt(1.0 + r * r / f2)
        H = (J * w[:, None]).T @ J
        g = J.T @ (w * r)
        hd = D * max(float(np.mean(np.diag(H) / D)), 1e-300)   # damping in the metric of x_scale, sized like H
        while True:
            try:
                step = np.linalg.solve(H + lam * np.diag(hd), -g)
            except np.linalg.LinAlgError:
                step = np.zeros_like(x)
            x_new = x + step
            r_new = fun(x_new)
            c_new = cost(r_new)
            if c_new <= c or lam > 1e12:
                break
            lam *= 4.0
        if c_new > c:   # no step lowers the cost: at the minimum
            break
        done = (c - c_new) <= rtol * max(c, 1e-300) or np.max(np.abs(step) / np.asarray(x_scale, float)) < 1e-8
        x, r, c = x_new, r_new, c_new
        lam = max(lam / 3.0, 1e-12)
        if done:
            break
    return x


def point_names(model, points: str = "fingertips") -> tuple[str, ...]:
    """The camera points the fit compares: the model's fingers (their tips) or the 20 keypoints after the wrist."""
    if points == "fingertips":
        return tuple(model.fingers)
    from handpipe.schemas import load_keypoint_layout

    lay = load_keypoint_layout()
    return tuple(n for n, par in zip(lay.names, lay.parents) if par >= 0)


def _point_fingers(model, points: str) -> list[str]:
    """The finger each camera point belongs to (keypoint names start with their finger's name)."""
    if points == "fingertips":
        return list(model.fingers)
    return [next(f for f in model.fingers if n.startswith(f + "_")) for n in point_names(model, points)]


def _points_model(model, points: str):
    """A model whose ``fingertips``/``jacobians`` are the camera points (``stages.keypoints.fk.keypoint_model``)."""
    if points == "fingertips":
        return model
    from handpipe.stages.keypoints.fk import keypoint_model

    kp = keypoint_model(model)
    if tuple(ch.finger for ch in kp.chains) != point_names(model, points):
        raise InputError(f"glove calibration: the keypoint model of {model.name} does not give the 20 keypoints in canonical order")
    return kp


def _median_tip_error(model, q: np.ndarray, tips: np.ndarray, valid: np.ndarray, points: str = "fingertips") -> float:
    """Median distance (m) of the fingertips (for keypoints: the five tip keypoints) between FK and camera."""
    names = point_names(model, points)
    sel = [i for i, n in enumerate(names) if points == "fingertips" or n.endswith("_tip")]
    mp = _points_model(model, points).fingertips(q)
    if points == "keypoints21":
        tips = align_frames(tips, mp, valid)
    d = np.linalg.norm(mp[:, sel] - tips[:, sel], axis=2)[valid[:, sel]]
    return float(np.median(d)) if len(d) else float("nan")


def compose(prior: Calibration, gain: np.ndarray, offset: np.ndarray) -> Calibration:
    """The calibration ``gain · prior(raw) + offset`` (offset in rad) in the prior's own model."""
    g = np.asarray(gain, float)
    o = np.asarray(offset, float)
    if isinstance(prior, MatrixCalibration):
        f = _UNITS[prior.unit]
        if len(prior.outputs) != len(g):
            raise InputError(f"calibration: expected {len(prior.outputs)} gains for the matrix outputs, found {len(g)}")
        return MatrixCalibration(prior.sensors, prior.matrix * g[:, None], prior.intercept * g + o / f, prior.outputs, prior.unit)
    if isinstance(prior, GainOffsetCalibration):
        # g·gain·(raw − offset) + o = (g·gain)·(raw − (offset − o/(g·gain)))
        ng = prior.gain * g
        return GainOffsetCalibration(prior.sensors, ng, prior.offset - np.where(ng != 0, o / np.where(ng != 0, ng, 1), 0.0))
    if isinstance(prior, PointMapCalibration):
        f = _UNITS[prior.unit]
        pts = [np.column_stack([p[:, 0], p[:, 1] * gi + oi / f]) for p, gi, oi in zip(prior.points, g, o)]
        return PointMapCalibration(prior.sensors, pts, prior.unit, prior.raw_scale)
    raise InputError(f"calibration: a fitted correction can be written into a gain_offset, point_map or matrix calibration "
                     f"of raw readings, found {prior.model} (recordings already in angles take no --calibration)")


RIGID_KEYPOINTS = ("wrist", "thumb_cmc", "index_mcp", "middle_mcp")   # keypoints fixed in the human24 hand frame


def camera_points(df, model, points: str = "fingertips") -> np.ndarray:
    """(n, P, 3) camera points of a ``fingertips`` table (``<finger>_tip_x/y/z``) or a ``keypoints`` table
    (``<joint>_x/y/z``, the 20 keypoints after the wrist), hand frame, m; NaN when missing."""
    from handpipe.stages.sync import camera_tips

    if points == "fingertips":
        return camera_tips(df, model.fingers)
    from handpipe.schemas import load_keypoint_layout
    from handpipe.stages.keypoints.fk import keypoints21
    from handpipe.stages.rigid import kabsch

    lay = load_keypoint_layout()
    allp = np.full((len(df), lay.n, 3), np.nan)
    for i, n in enumerate(lay.names):
        cols = [f"{n}_{c}" for c in "xyz"]
        if all(c in df.columns for c in cols):
            allp[:, i] = df[cols].to_numpy(dtype=float)
    # The keypoint hand frame takes its x axis toward the little MCP, which the palm arch moves; the model's
    # hand frame is rigid with the wrist, the thumb's TMC joint and the index and middle metacarpals (their CMC
    # joints do not move).  So each frame's keypoints are moved, rigidly, onto those four model points (the thumb
    # base gives the rotation about the palm's long axis a lever several times the index-middle MCP spacing).
    ref = [lay.index(n) for n in RIGID_KEYPOINTS]
    Q = keypoints21(model, np.zeros((1, model.n_joints)))[0, ref]
    P = allp[:, ref]
    ok = np.isfinite(P).all(axis=(1, 2))
    out = np.full_like(allp, np.nan)
    if ok.any():
        R, t, _ = kabsch(P[ok], np.broadcast_to(Q, P[ok].shape))
        out[ok] = np.einsum("nij,nkj->nki", R, allp[ok]) + t[:, None, :]
    return out[:, [lay.index(n) for n in point_names(model, points)]]


def paired_frames(sensors_df, vision_df, sync_df, subject: str, sensor_names, model, points: str = "fingertips"):
    """Camera frames of ``subject`` with the prior-calibrated glove sensors interpolated at their glove times
    (``stages.sync.glove_at_camera_times`` with the session's fitted clock): (sensors (n, S), points (n, P, 3),
    camera times (n,) s, each session's placed after the previous one's so that no two sessions share a time).
    ``vision_df``: the ``fingertips`` table, or the ``keypoints`` table with ``points="keypoints21"``."""
    from handpipe.stages.sync import glove_at_camera_times

    P = len(point_names(model, points))
    S_out, T_out, t_out = [], [], []
    t_end = 0.0
    for _, row in sync_df[sync_df["subject"] == subject].iterrows():
        if not np.isfinite(row["offset_s"]):
            continue
        g = sensors_df[(sensors_df["subject"] == subject) & (sensors_df["session"] == row["session"])
                       & (sensors_df["trial"] == row["glove_trial"])].sort_values("t")
        cam = vision_df[(vision_df["subject"] == subject) & (vision_df["session"] == row["session"])]
        if not len(g) or not len(cam):
            continue
        S_out.append(glove_at_camera_times(g["t"].to_numpy(float), g[list(sensor_names)].to_numpy(float),
                                           cam["t"].to_numpy(float), float(row["offset_s"]), float(row["drift_ppm"])))
        T_out.append(camera_points(cam, model, points))
        tc = cam["t"].to_numpy(float)
        t_out.append(tc - np.nanmin(tc) + t_end)
        t_end = float(np.nanmax(t_out[-1])) + 3600.0
    if not S_out:
        return np.zeros((0, len(sensor_names))), np.zeros((0, P, 3)), np.zeros(0)
    return np.vstack(S_out), np.concatenate(T_out), np.concatenate(t_out)


def unaligned_reason(sync_rows) -> str:
    """One line for sync rows none of which could be aligned: how many, and each distinct reason once."""
    why = list(dict.fromkeys(str(m).removeprefix("unobservable: ") for m in sync_rows["method"]))
    return (f"clock alignment unobservable for {len(sync_rows)} of {len(sync_rows)} glove recordings"
            + (f": {why[0]}" if why else "") + (f" (and {len(why) - 1} other reason(s))" if len(why) > 1 else ""))


def fit_subjects(sensors_df, vision_df, sync_df, lengths: dict, sensor_names, mapping_matrix, *,
                 subjects=None, only_sensors=None, points: str = "fingertips", **settings):
    """Fit every subject (or ``subjects``): the ``glove_calibration`` table and subject -> fitted estimator.
    ``vision_df``: the camera's ``fingertips`` table, or its ``keypoints`` table with ``points="keypoints21"``."""
    import pandas as pd

    from handpipe.stages.handmodel import load_hand
    from handpipe.stages.sync import subject_model

    human = load_hand("human24")
    todo = sorted(set(sync_df["subject"].astype(str))) if subjects is None else list(subjects)
    rows, fits = [], {}
    A = np.asarray(mapping_matrix, float)
    for subj in todo:
        if subj not in set(sync_df["subject"].astype(str)):
            raise InputError(f"sync/: expected a clock alignment for subject {subj}, found none (run handpipe fit sync first)")
        model = subject_model(human, lengths.get(subj))
        S, T, t = paired_frames(sensors_df, vision_df, sync_df, subj, sensor_names, model, points)
        rows_sync = sync_df[sync_df["subject"] == subj]
        why_not = None if np.isfinite(rows_sync["offset_s"].to_numpy(float)).any() else unaligned_reason(rows_sync)
        mask = None if only_sensors is None else np.array([n in only_sensors for n in sensor_names])
        est = GloveCalibrationFit(points=points, **settings).fit(S, T, model, A, tuple(sensor_names), mask, times=t)
        if only_sensors is not None:
            for i, n in enumerate(sensor_names):
                if n not in only_sensors:
                    est.reasons_[i] = "not selected (--sensors)"
        if why_not:
            est.reasons_ = [r if r.startswith("does not move") else why_not for r in est.reasons_]
        fits[subj] = est
        for i, n in enumerate(sensor_names):
            rows.append({"subject": subj, "sensor": n, "gain": float(est.gain_[i]), "offset": float(est.offset_[i]),
                         "gain_se": float(est.gain_se_[i]), "offset_se": float(est.offset_se_[i]),
                         "observed": bool(est.observed_[i]), "reason": est.reasons_[i] or None})
    return pd.DataFrame(rows), fits
