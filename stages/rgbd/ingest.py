"""RGB-D ingest as computations: frames → markers → palm pose → fingertips in the hand frame → subjects.

``process_chunk`` decodes and measures a chunk of frames (run on several processes through
``pipeline.runner.map_partitions``); ``build_tables`` turns the per-frame arrays into the
``frames``, ``markers``, ``palm_pose``, ``fingertips`` and ``subjects`` tables, doing the
open-hand calibration of each subject and the batched palm fits.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import pandas as pd

from handpipe.schemas import FINGERS

from . import frames as fr
from .detect import LOW, MISSING, NO_DEPTH, OK, STATUS, MarkerDetector
from .intrinsics import Intrinsics
from .markers import MarkerConfig
from .palm import calibrate_open_hand, finger_rays, fit_palm, kabsch, rotation_to_quaternion

SOURCES = ("none", "detect", "click")


@dataclass
class ChunkTask:
    color: list[str]
    depth: list[str]
    clicks: list[list[tuple[int, float, float]]]   # per frame: (label index, u, v)
    config: MarkerConfig
    intr: Intrinsics
    depth_scale: float
    detect: bool = True
    max_pixels: int | None = None   # refuse PNGs declaring more (checked from the header, before inflating)


@dataclass
class ChunkResult:
    uv: np.ndarray       # (n, L, 2)
    depth: np.ndarray    # (n, L)
    xyz: np.ndarray      # (n, L, 3)
    conf: np.ndarray     # (n, L)
    status: np.ndarray   # (n, L) int8
    area: np.ndarray     # (n, L)
    source: np.ndarray   # (n, L) int8
    size: np.ndarray     # (n, 2) width, height


def process_chunk(task: ChunkTask) -> ChunkResult:
    """Decode and measure the frames of one chunk (module-level so it pickles to worker processes)."""
    import cv2
    # parallelism is across processes: OpenCV's own threads would fight them.  The parent sets 1
    # before forking (see ``single_threaded_opencv``); touching OpenCV's pool in a forked child
    # whose parent had used it deadlocks, so only a spawned child sets it here.
    if cv2.getNumThreads() != 1:
        cv2.setNumThreads(1)
    det = MarkerDetector(task.config, task.intr, task.depth_scale, channel_order="rgb")
    n, L = len(task.color), det.n
    out = ChunkResult(np.full((n, L, 2), np.nan), np.full((n, L), np.nan), np.full((n, L, 3), np.nan),
                      np.zeros((n, L)), np.full((n, L), MISSING, np.int8), np.zeros((n, L)), np.zeros((n, L), np.int8),
                      np.zeros((n, 2), np.int64))
    for i in range(n):
        rgb, raw = fr.read_pair(task.color[i], task.depth[i], channel_order="rgb", max_pixels=task.max_pixels,
                                expect=(task.intr.width, task.intr.height) if task.intr.width else None)
        out.size[i] = raw.shape[1], raw.shape[0]
        if task.intr.width and (raw.shape[1], raw.shape[0]) != (task.intr.width, task.intr.height):
            from handpipe.schemas.errors import InputError
            raise InputError(f"{task.depth[i]}: expected {task.intr.width}x{task.intr.height} images (the intrinsics' size), "
                             f"found {raw.shape[1]}x{raw.shape[0]} (wrong `intrinsics`?)", param="intrinsics")
        r = det.detect(rgb if task.detect else None, raw, task.clicks[i] if task.clicks else None)
        out.uv[i], out.depth[i], out.xyz[i], out.conf[i] = r.uv, r.depth, r.xyz, r.conf
        out.status[i], out.area[i], out.source[i] = r.status, r.area, r.source
    return out


class single_threaded_opencv:
    """Context: OpenCV single-threaded in this process (restored after), so forked workers inherit a quiet pool."""

    def __enter__(self):
        import cv2
        self._n = cv2.getNumThreads()
        cv2.setNumThreads(1)
        return self

    def __exit__(self, *exc):
        import cv2
        cv2.setNumThreads(self._n)


def concat_results(parts: Sequence[ChunkResult]) -> ChunkResult:
    return ChunkResult(*[np.concatenate([getattr(p, f) for p in parts]) for f in
                         ("uv", "depth", "xyz", "conf", "status", "area", "source", "size")])


@dataclass
class IngestResult:
    tables: dict[str, pd.DataFrame]
    summary: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def _panel_arrays(cfg: MarkerConfig, res: ChunkResult):
    labels = cfg.labels
    pidx = [labels.index(p) for p in cfg.panel_labels]
    tidx = [labels.index(f"{f}_tip") if f"{f}_tip" in labels else -1 for f in FINGERS]
    ok = res.status == OK
    pan = np.where(ok[:, pidx, None], res.xyz[:, pidx], np.nan)
    # a raised point (on a post) is seen at its side wall and between depth holes: less reliable than
    # the plate-fitted coplanar discs, so it counts less in the rigid fit
    raised = np.array([cfg.panel_layout[p][2] > 1e-4 for p in cfg.panel_labels])
    w = np.where(ok[:, pidx], res.conf[:, pidx], 0.0) * np.where(raised, float(cfg.detection["raised_point_weight"]), 1.0)
    tips = np.full((len(res.xyz), len(FINGERS), 3), np.nan)
    tconf = np.zeros((len(res.xyz), len(FINGERS)))
    for j, i in enumerate(tidx):
        if i >= 0:
            tips[:, j] = np.where(ok[:, i, None], res.xyz[:, i], np.nan)
            tconf[:, j] = res.conf[:, i]
    return pan, w, tips, tconf


def build_tables(meta: pd.DataFrame, res: ChunkResult, cfg: MarkerConfig, hand, *, method: str = "rigid",
                 hand_name: str = "human24") -> IngestResult:
    """Tables from the per-frame measurements.

    ``meta``: one row per frame (same order as ``res``) with subject, session, trial, frame, sample,
    t, grasp, object, open_hand, format, color_path, depth_path, fx, fy, cx, cy, depth_scale, width,
    height.  ``hand``: the HandModel whose frame is the hand frame (its finger bases and open-hand
    directions calibrate each subject).  The same as ``calibrate_subjects`` on the open-hand frames and
    ``frame_tables`` on any split of the frames (what the partition tasks of ``ingest rgbd`` do).
    """
    open_mask = meta["open_hand"].to_numpy(bool)
    cal = calibrate_subjects(meta[open_mask], _take(res, np.flatnonzero(open_mask)), list(dict.fromkeys(meta["subject"])),
                             cfg, hand, hand_name=hand_name)
    out = frame_tables(meta, res, cfg, cal.mounts, method=method)
    out.tables["subjects"] = cal.table
    out.summary.update(subjects=len(cal.mounts), subjects_calibrated=int(cal.table["calibrated"].sum()))
    out.warnings[:0] = cal.warnings
    return out


def _take(res: ChunkResult, idx: np.ndarray) -> ChunkResult:
    return ChunkResult(*[getattr(res, f)[idx] for f in ("uv", "depth", "xyz", "conf", "status", "area", "source", "size")])


@dataclass
class SubjectCalibration:
    table: pd.DataFrame                 # the ``subjects`` table
    mounts: dict[str, np.ndarray]       # subject -> 4x4 panel -> hand transform
    warnings: list[str] = field(default_factory=list)


def calibrate_subjects(meta_open: pd.DataFrame, res_open: ChunkResult | None, subjects: Sequence[str], cfg: MarkerConfig, hand, *,
                       hand_name: str = "human24") -> SubjectCalibration:
    """Each subject's panel mount and finger lengths from its open-hand frames (``meta_open``/``res_open``:
    the open-hand frames only, of all ``subjects``)."""
    warnings: list[str] = []
    if res_open is not None and len(meta_open):
        pan, w, tips, _ = _panel_arrays(cfg, res_open)
        fit_p = fit_palm(pan, cfg.panel_points(), w, "rigid", int(cfg.detection["min_panel_points"]))  # camera → panel
    names, bases, dirs = finger_rays(hand)
    order = [names.index(f) for f in FINGERS]
    bases, dirs = bases[order], dirs[order]
    subj_rows = []
    T_hp_of: dict[str, np.ndarray] = {}
    subj_arr = meta_open["subject"].to_numpy(object)
    for s in subjects:
        sel = np.flatnonzero(subj_arr == s)
        T = cfg.panel_mount.copy()
        row: dict[str, Any] = {"subject": s, "calibrated": False, "hand_model": hand_name, "open_hand_trial": None,
                               "open_hand_frames": int(len(sel)), "calib_residual_m": np.nan}
        lengths = {f: np.nan for f in FINGERS}
        if len(sel):
            row["open_hand_trial"] = ",".join(dict.fromkeys(meta_open["trial"].iloc[sel].astype(str)))
            # fingertips in the panel frame, averaged over the open-hand frames (the panel is rigid)
            R, t = fit_p.R[sel], fit_p.t[sel]
            tp = np.einsum("nij,nfj->nfi", R, tips[sel]) + t[:, None, :]
            good = np.isfinite(tp).all(-1)
            cnt = good.sum(0)
            mean = np.where(cnt[:, None] > 0, np.nansum(np.where(good[..., None], tp, 0.0), 0) / np.maximum(cnt, 1)[:, None], np.nan)
            if np.isfinite(mean).all(-1).sum() >= 3:
                cal = calibrate_open_hand(mean, bases, dirs, FINGERS, cfg.panel_mount)
                T = cal.T_hand_panel
                lengths = cal.lengths
                row["calibrated"] = True
                row["calib_residual_m"] = cal.residual
            else:
                warnings.append(f"subject {s}: open-hand frame(s) show fewer than 3 fingertips with a palm pose; "
                                f"using the marker config's nominal panel mount and no finger lengths")
        else:
            warnings.append(f"subject {s}: no open-hand frame (mark one with open_hand in frames.csv or --open-hand); "
                            f"using the marker config's nominal panel mount and no finger lengths")
        T_hp_of[s] = T
        for f in FINGERS:
            row[f"{f}_length_m"] = lengths[f]
        q = rotation_to_quaternion(T[:3, :3])
        row.update(mount_qw=q[0], mount_qx=q[1], mount_qy=q[2], mount_qz=q[3],
                   mount_tx=T[0, 3], mount_ty=T[1, 3], mount_tz=T[2, 3])
        subj_rows.append(row)
    return SubjectCalibration(pd.DataFrame(subj_rows), T_hp_of, warnings)


# a hand grasping in front of an RGB-D camera (grasp recordings: 0.3-1.2 m): marker depths outside this range (m)
# mean a wrong depth scale, not a far hand
PLAUSIBLE_DEPTH_M = (0.1, 2.5)


def depth_counts(depth: np.ndarray) -> dict[str, int]:
    """Markers with a depth, and those nearer or farther than a hand can be (``PLAUSIBLE_DEPTH_M``): counts that add
    up over the frames' chunks (the command warns about the depth scale from them)."""
    d = np.asarray(depth, float)
    ok = np.isfinite(d) & (d > 0)
    lo, hi = PLAUSIBLE_DEPTH_M
    return {"marker_depths": int(ok.sum()), "marker_depths_near": int((ok & (d < lo)).sum()),
            "marker_depths_far": int((ok & (d > hi)).sum())}


def frame_tables(meta: pd.DataFrame, res: ChunkResult, cfg: MarkerConfig, mounts: dict[str, np.ndarray], *,
                 method: str = "rigid") -> IngestResult:
    """The ``frames``, ``markers``, ``palm_pose`` and ``fingertips`` rows of some frames (every frame on its own:
    any split of the frames gives the same rows), with the subjects' panel mounts from ``calibrate_subjects``."""
    n = len(meta)
    ids = meta[["subject", "session", "trial", "frame", "sample"]].reset_index(drop=True)
    labels = cfg.labels
    L = len(labels)
    # ---- markers (long: every label of every frame)
    rep = ids.loc[ids.index.repeat(L)].reset_index(drop=True)
    markers = rep.assign(
        label=np.tile(np.array(labels, dtype=object), n),
        source=np.array(SOURCES, dtype=object)[res.source.reshape(-1)],
        status=np.array(STATUS, dtype=object)[res.status.reshape(-1)],
        u=res.uv[..., 0].reshape(-1), v=res.uv[..., 1].reshape(-1), depth=res.depth.reshape(-1),
        x=res.xyz[..., 0].reshape(-1), y=res.xyz[..., 1].reshape(-1), z=res.xyz[..., 2].reshape(-1),
        confidence=res.conf.reshape(-1), area_px=res.area.reshape(-1))
    pan, w, tips, tconf = _panel_arrays(cfg, res)
    layout_p = cfg.panel_points()
    open_mask = meta["open_hand"].to_numpy(bool)
    subj_arr = meta["subject"].to_numpy(object)
    # ---- camera → hand per frame, against each subject's layout in the hand frame
    layout_h = np.empty((n, len(layout_p), 3))
    for s in dict.fromkeys(subj_arr):
        T = mounts[s]
        layout_h[subj_arr == s] = layout_p @ T[:3, :3].T + T[:3, 3]
    fit = fit_palm(pan, layout_h, w, method, int(cfg.detection["min_panel_points"]))
    q = rotation_to_quaternion(fit.R)
    pose_ok = np.isfinite(fit.residual)
    palm = ids.assign(qw=q[:, 0], qx=q[:, 1], qy=q[:, 2], qz=q[:, 3], tx=fit.t[:, 0], ty=fit.t[:, 1], tz=fit.t[:, 2],
                      residual_m=fit.residual, n_points=fit.n_points.astype(np.int64), method=method,
                      status=np.where(pose_ok, "ok", "too_few_points"))
    tips_h = np.einsum("nij,nfj->nfi", fit.A, tips) + fit.t[:, None, :]
    ft = ids.assign(t=meta["t"].to_numpy(float), grasp=meta["grasp"].to_numpy(object), object=meta["object"].to_numpy(object),
                    open_hand=open_mask)
    for j, f in enumerate(FINGERS):
        for k, a in enumerate("xyz"):
            ft[f"{f}_tip_{a}"] = tips_h[:, j, k]
    for j, f in enumerate(FINGERS):
        ft[f"{f}_tip_conf"] = tconf[:, j]
    ft["palm_residual_m"] = fit.residual
    frames_df = meta[["subject", "session", "trial", "frame", "sample", "t", "grasp", "object", "open_hand", "format",
                      "color_path", "depth_path", "fx", "fy", "cx", "cy", "depth_scale", "width", "height"]].reset_index(drop=True)
    st = res.status
    summary = {"frames": n, "palm_pose_ok": int(pose_ok.sum()),
               "markers_ok": int((st == OK).sum()), "markers_low_confidence": int((st == LOW).sum()),
               "markers_no_depth": int((st == NO_DEPTH).sum()), "markers_missing": int((st == MISSING).sum()),
               "fingertips_valid": int(np.isfinite(tips_h).all(-1).sum()), "fingertips_total": int(n * len(FINGERS)),
               **depth_counts(res.depth)}
    return IngestResult({"frames": frames_df, "markers": markers, "palm_pose": palm, "fingertips": ft}, summary)


def panel_to_camera(cfg: MarkerConfig, res: ChunkResult):
    """Camera → panel rigid transforms per frame (R, t, rms) — for inspection and tests."""
    pan, w, _, _ = _panel_arrays(cfg, res)
    R, t, rms = kabsch(np.nan_to_num(pan), np.broadcast_to(cfg.panel_points(), pan.shape), w)
    return R, t, rms
