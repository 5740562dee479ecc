"""``handpipe ingest rgbd``: folders of RGB-D frames → frames, markers, palm_pose, fingertips, subjects tables."""
from __future__ import annotations

import csv
import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Optional

import typer

from . import options, runner, ui
from .errors import InputError
from .paths import source_key

if TYPE_CHECKING:  # for annotations only: the modules are imported inside the functions that use them
    import pandas as pd

FIT_METHODS = ("rigid", "affine")


def _parse_clicks(path: Path, label_index: dict[str, int]):
    """CSV frame,label,u,v[,trial][,subject] → {(subject|None, trial|None, frame): [(label idx, u, v)]}, quarantine rows."""
    import numpy as np

    rows: dict = {}
    bad = []
    src = source_key(path)   # the quarantine's key for this file, however it was typed
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: expected a readable CSV of clicks, found {e.__class__.__name__}") from None
    rd = csv.DictReader(text.splitlines())
    need = {"frame", "label", "u", "v"}
    if rd.fieldnames is None or not need <= {c.strip() for c in rd.fieldnames}:
        raise InputError(f"{path}:1: expected a header with columns frame,label,u,v[,trial][,subject], found {rd.fieldnames}")
    for i, r in enumerate(rd, start=2):
        r = {k.strip(): (v.strip() if isinstance(v, str) else v) for k, v in r.items() if k is not None}
        raw = ",".join(str(r.get(k, "")) for k in ("frame", "label", "u", "v"))
        lab = r.get("label", "")
        if lab not in label_index:
            bad.append((src, i, f"expected a marker label ({', '.join(label_index)}), found {lab!r}", raw))
            continue
        try:
            fr_, u, v = int(r["frame"]), float(r["u"]), float(r["v"])
        except (TypeError, ValueError):
            bad.append((src, i, "expected integer frame and numeric u, v", raw))
            continue
        if not (np.isfinite(u) and np.isfinite(v)) or fr_ < 0:
            bad.append((src, i, "expected frame >= 0 and finite u, v", raw))
            continue
        key = (r.get("subject") or None, r.get("trial") or None, fr_)
        rows.setdefault(key, []).append((label_index[lab], u, v, i))
    return rows, bad


def ingest_rgbd_cmd(
    paths: list[Path] = typer.Argument(..., help="Recording folders (handpipe layout with frames.csv, Open3D color/ + depth/, "
                                                 "or TUM rgb.txt + depth.txt), or folders holding them."),
    out: Path = typer.Option(..., "--out", help="Dataset directory to write the tables into."),
    intrinsics: Optional[Path] = typer.Option(None, "--intrinsics", help="Camera intrinsics file (Open3D JSON; JSON/YAML with "
                                              "fx, fy, cx/ppx, cy/ppy, e.g. DexYCB/RealSense; ROS camera_info). "
                                              "Default: the recording's own intrinsics.json / intrinsic.json."),
    depth_scale: Optional[float] = options.number(None, "--depth-scale", gt=0, le=1e7, help="Depth PNG units per metre (z = value / S). Default: "
                                                "the intrinsics file's depth_scale, else 1000 (5000 for TUM)."),
    markers: str = typer.Option("default", "--markers", help="Marker config: a shipped name or a JSON file (colours, HSV "
                                "thresholds, marker sizes in mm, panel layout)."),
    clicks: Optional[Path] = typer.Option(None, "--clicks", help="Manual picks, CSV frame,label,u,v[,trial][,subject] "
                                          "(pixels); a click replaces the detection of its label in that frame."),
    detect: bool = typer.Option(True, "--detect/--no-detect", help="Detect coloured markers (--no-detect: clicks only)."),
    subject: Optional[str] = typer.Option(None, "--subject", help="Subject id for recordings that do not name one (default S01)."),
    session: Optional[str] = typer.Option(None, "--session", help="Session id for recordings that do not name one (default 1)."),
    open_hand: Optional[str] = typer.Option(None, "--open-hand", help="Open-hand calibration frame of each subject without "
                                            "open_hand flags: N (frame N of its first recording) or TRIAL:N."),
    hand: str = typer.Option("human24", "--hand", help="Hand model defining the hand frame and finger bases (human24: Cobos et al.'s 24-DoF model)."),
    fit: str = typer.Option("rigid", "--fit", help="Palm fit: rigid (Kabsch) or affine (needs 4 non-coplanar panel points)."),
    jobs: int = options.number(0, "--jobs", "-j", ge=0, le=4096, help="Worker processes (0: one per core)."),
    chunk: int = options.number(32, "--chunk", ge=1, le=1_000_000, help="Frames per worker task."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Run the frame chunks on a Dask cluster: tcp://HOST:8786, "
                                            "or local:N for N local worker processes (default: $HANDPIPE_SCHEDULER, "
                                            "[runner] scheduler, else the local pool of --jobs). See docs/cluster.md."),
    export_cloud: Optional[int] = options.number(None, "--export-cloud", ge=0, le=10**9, integer=True, help="Also write the coloured point cloud (PLY, "
                                               "camera frame, m) of this sample of each subject to DATASET/clouds/."),
    force: bool = typer.Option(False, "--force", help="Re-run even if inputs and parameters are unchanged."),
    replace: bool = typer.Option(False, "--replace", help="Replace the whole tables. Default: replace only the recordings "
                                 "(subject/session/trial) and subjects read now and keep the dataset's others."),
    allow_outside_paths: bool = typer.Option(False, "--allow-outside-paths", help="Accept image paths in frames.csv / rgb.txt "
                                             "that lead outside the recording folder."),
    max_pixels: int = options.number(100_000_000, "--max-pixels", ge=1, le=10**12, help="Refuse images whose header declares more pixels "
                                   "(width x height; checked before decoding)."),
    wait: Optional[float] = options.wait(),
) -> None:
    """Detect fingertip and palm-panel markers in RGB-D frames; write fingertips in the hand frame (m) and subject finger lengths (m)."""
    import numpy as np
    import pandas as pd

    from handpipe.stages.handmodel import load_hand
    from handpipe.stages.rgbd import frames as fr
    from handpipe.stages.rgbd.ingest import ChunkTask, calibrate_subjects, concat_results, process_chunk, single_threaded_opencv
    from handpipe.stages.rgbd.intrinsics import load_intrinsics
    from handpipe.stages.rgbd.markers import load_markers

    if fit not in FIT_METHODS:
        raise InputError(f"--fit: expected one of {', '.join(FIT_METHODS)}, found {fit!r}")
    cfg = load_markers(markers)
    hand_model = load_hand(hand)
    recs = fr.discover(paths, allow_outside=allow_outside_paths)
    intr_override = load_intrinsics(intrinsics) if intrinsics else None
    label_index = {lab: i for i, lab in enumerate(cfg.labels)}
    click_rows, quarantine = _parse_clicks(clicks, label_index) if clicks else ({}, [])
    if click_rows and len(recs) > 1 and any(k[1] is None for k in click_rows):
        raise InputError(f"{clicks}:1: expected a 'trial' column when several recordings are given, found none")

    metas, frame_src, input_files = [], [], []
    used_clicks = set()
    cams: list = []
    per_subject_count: dict[str, int] = {}
    for rec in recs:
        intr = intr_override or rec.intrinsics
        if intr is None:
            raise InputError(f"{rec.root}: expected camera intrinsics (intrinsics.json / intrinsic.json in the folder), "
                             f"found none; pass --intrinsics FILE")
        scale = depth_scale or intr.depth_scale or fr.DEFAULT_DEPTH_SCALE[rec.kind]
        df = rec.frames.copy()
        if not len(df):
            raise InputError(f"{rec.root}: expected frames, found an empty recording")
        missing = [p for p in list(df["color"]) + list(df["depth"]) if not os.path.exists(p)]
        if missing:
            raise InputError(f"{missing[0]}: expected an image file, found nothing there "
                             f"({len(missing)} missing file(s) in {rec.root}); nothing was written")
        if intr.width is None or intr.height is None:
            intr = intr.with_size(*fr.image_size(df["color"].iloc[0]))
        for c, default in (("subject", subject or "S01"), ("session", session or "1"), ("trial", rec.name)):
            if c not in df.columns:
                df[c] = default
            else:
                df[c] = df[c].fillna(default).astype(str)
        for c in ("grasp", "object"):
            if c not in df.columns:
                df[c] = None
        if "open_hand" not in df.columns:
            df["open_hand"] = False
        df["format"] = rec.kind
        # absolute (symlinks resolved): the report and other commands may run from any directory
        df["color_path"] = [str(Path(p).resolve()) for p in df["color"]]
        df["depth_path"] = [str(Path(p).resolve()) for p in df["depth"]]
        df["fx"], df["fy"], df["cx"], df["cy"] = intr.fx, intr.fy, intr.cx, intr.cy
        df["depth_scale"], df["width"], df["height"] = float(scale), int(intr.width), int(intr.height)
        # per-frame clicks of this recording
        fclicks = []
        for sj, tr, f in zip(df["subject"], df["trial"], df["frame"]):
            picks = []
            for key in ((sj, tr, int(f)), (None, tr, int(f)), (sj, None, int(f)), (None, None, int(f))):
                if key in click_rows:
                    picks += [(i, u, v) for i, u, v, _ in click_rows[key]]
                    used_clicks.add(key)
            fclicks.append(picks)
        # per frame: its images and clicks, and its recording's camera (one camera per task)
        frame_src += [(len(metas), c, d, k) for c, d, k in zip(df["color"], df["depth"], fclicks)]
        metas.append(df)
        cams.append((intr, float(scale)))
        input_files += rec.index_files + [Path(p) for p in df["color"]] + [Path(p) for p in df["depth"]]
    for key, picks in click_rows.items():
        if key not in used_clicks:
            for _, u, v, line in picks:
                quarantine.append((source_key(clicks), line, f"expected a frame of the recordings, found no frame {key[2]}"
                                   + (f" in trial {key[1]}" if key[1] else ""), f"{key[2]},{u},{v}"))
    meta = pd.concat(metas, ignore_index=True)
    meta = meta.sort_values(["subject", "session", "trial", "frame"], kind="stable")
    order = meta.index.to_numpy()
    meta = meta.reset_index(drop=True)
    for s in dict.fromkeys(meta["subject"]):
        sel = (meta["subject"] == s).to_numpy()
        per_subject_count[s] = int(sel.sum())
        meta.loc[sel, "sample"] = np.arange(sel.sum())
        if not meta.loc[sel, "open_hand"].any() and open_hand is not None:
            trial, _, num = open_hand.rpartition(":")
            try:
                k = int(num)
            except ValueError:
                raise InputError(f"--open-hand: expected N or TRIAL:N, found {open_hand!r}") from None
            trials = list(dict.fromkeys(meta.loc[sel, "trial"]))
            trial = trial or trials[0]
            hit = sel & (meta["trial"] == trial).to_numpy() & (meta["frame"] == k).to_numpy()
            if not hit.any():
                raise InputError(f"--open-hand: expected frame {k} in trial {trial!r} of subject {s}, found no such frame "
                                 f"(trials: {', '.join(trials)})")
            meta.loc[hit, "open_hand"] = True
    meta["sample"] = meta["sample"].astype(np.int64)
    runner.hold_writer_lock(out, log=ui.info)   # the dataset's tables below are read holding the lock (docs/datasets.md)
    _guard_keypoint_rows(out, meta, replace)
    if not replace:
        _continue_sample_numbers(meta, out)
    meta["open_hand"] = meta["open_hand"].astype(bool)
    if clicks:
        input_files.append(clicks)
    if intrinsics:
        input_files.append(intrinsics)
    if Path(markers).suffix == ".json":
        input_files.append(Path(markers))
    params = {"markers": cfg.name, "marker_config": cfg.source if Path(markers).suffix == ".json" else markers,
              "depth_scale": depth_scale, "detect": detect, "subject": subject, "session": session,
              "open_hand": open_hand, "hand": hand, "fit": fit, "export_cloud": export_cloud,
              "paths": [str(Path(p).resolve()) for p in paths], "replace": replace}
    n_jobs = jobs if jobs > 0 else (os.cpu_count() or 1)
    sched = runner.resolve_scheduler(scheduler)

    # partition tasks over the frames in table order (runs of one recording, ``--chunk`` frames each): task i
    # writes part i of every frame table, so the parts read back in that order whatever ran them
    src = [frame_src[i] for i in order]

    def task_of(rows: np.ndarray) -> ChunkTask:
        intr, scale = cams[src[rows[0]][0]]
        return ChunkTask([src[i][1] for i in rows], [src[i][2] for i in rows], [src[i][3] for i in rows], cfg, intr, scale,
                         detect, max_pixels)

    rec_of = np.array([f[0] for f in src])
    runs = np.flatnonzero(np.diff(rec_of)) + 1
    chunks = [c for run in np.split(np.arange(len(src)), runs) for c in np.array_split(run, -(-len(run) // max(chunk, 1)))]
    open_rows = np.flatnonzero(meta["open_hand"].to_numpy(bool))
    open_runs = np.split(open_rows, np.flatnonzero(np.diff(rec_of[open_rows])) + 1) if len(open_rows) else []

    def compute(ctx: runner.StageContext) -> runner.StageOutput:
        from . import rgbd_partitions as rp

        with ui.progress("rgbd frames", len(chunks)) as bar, single_threaded_opencv(), \
                runner.partition_executor(n_jobs, sched, len(chunks)) as ex:
            # 1. the open-hand frames (a few per subject): each subject's panel mount and finger lengths
            got = runner.run_partitions(ex, process_chunk, [task_of(r) for r in open_runs])
            cal = calibrate_subjects(meta.iloc[open_rows], concat_results(got) if got else None, list(dict.fromkeys(meta["subject"])),
                                     cfg, hand_model, hand_name=hand)
            # 2. every chunk of frames: detect, fit, and write its own parts (only counts come back)
            tasks = [{"chunk": task_of(rows), "meta": meta.iloc[rows], "mounts": cal.mounts, "method": fit, "index": k, "ctx": ctx}
                     for k, rows in enumerate(chunks)]
            results = runner.run_partitions(ex, rp.run_task, tasks, bar.advance)
        for w in cal.warnings:
            ui.warn(w)
        staged, hashes = rp.finish(ctx, results)
        q = pd.DataFrame(quarantine, columns=["source", "line", "reason", "content"])
        tables = {"subjects": cal.table, "rgbd_quarantine": q}
        files = {}
        if export_cloud is not None:
            files = _clouds(meta, export_cloud)
        summary = {"frames": 0}
        for r in results:
            for k, v in r["summary"].items():
                summary[k] = summary.get(k, 0) + v
        summary.update(subjects=len(cal.mounts), subjects_calibrated=int(cal.table["calibrated"].sum()), quarantined=len(q),
                       depth_scales=[float(x) for x in sorted(meta["depth_scale"].unique())])
        merge = {}
        if not replace:   # incremental: the recordings and subjects read now replace their own rows, all others are kept
            recs = runner.Replace(("subject", "session", "trial"),
                                  set(zip(meta["subject"].astype(str), meta["session"].astype(str), meta["trial"].astype(str))), "recording")
            merge = {t: recs for t in staged}
            merge["subjects"] = runner.Replace(("subject",), {(s,) for s in meta["subject"].astype(str)}, "subject")
            merge["rgbd_quarantine"] = runner.Replace(("source",), {(source_key(clicks),)} if clicks else set(), "source file")
        return runner.StageOutput(tables=tables, summary=summary, files=files, replace=merge, staged=staged, staged_hashes=hashes)

    r = runner.run_stage("ingest.rgbd", out, params, input_files, compute, force=force, log=ui.info)
    if not r.skipped:
        s = r.summary
        ui.out.print(f"{out}: {s.get('frames', 0)} frames, {s.get('subjects', 0)} subject(s) "
                     f"({s.get('subjects_calibrated', 0)} calibrated), palm pose in {s.get('palm_pose_ok', 0)} frames, "
                     f"fingertips {s.get('fingertips_valid', 0)}/{s.get('fingertips_total', 0)}, "
                     f"markers ok {s.get('markers_ok', 0)}, low confidence {s.get('markers_low_confidence', 0)}, "
                     f"missing {s.get('markers_missing', 0)}; {r.seconds:.1f} s")
        nd, near, far = s.get("marker_depths", 0), s.get("marker_depths_near", 0), s.get("marker_depths_far", 0)
        if nd and (near + far) > nd / 2:
            from handpipe.stages.rgbd.ingest import PLAUSIBLE_DEPTH_M

            lo, hi = PLAUSIBLE_DEPTH_M
            ui.warn(f"{out}: {near + far} of {nd} marker depths are {'nearer than' if near >= far else 'farther than'} "
                    f"a hand can be ({lo:g}-{hi:g} m from the camera): is the depth scale right? (--depth-scale: depth "
                    f"PNG units per metre; this run used {', '.join(f'{x:g}' for x in s.get('depth_scales', []))})")
        m = r.merged.get("frames")
        if m:
            ui.out.print(f"frames: added {m['added']}, replaced {m['replaced']}, kept {m['kept']} recording(s) of the dataset "
                         f"({r.rows.get('frames')} frames in all; --replace replaces the whole tables)")


def _guard_keypoint_rows(out: Path, meta: pd.DataFrame, replace: bool) -> None:
    """``palm_pose``, ``fingertips`` and ``subjects`` are shared with ``ingest keypoints`` (its rows: method
    "keypoints"): a subject with keypoint recordings, or ``--replace`` over any, is refused, as ``ingest keypoints``
    refuses the reverse; its keypoints/ would no longer match those tables."""
    from . import catalog, io

    pp = out / catalog.TABLES["palm_pose"].path
    if not io.table_exists(pp):
        return
    old = io.read_table(pp, columns=["subject", "session", "trial", "method"])
    kp = old[old["method"].astype(str) == "keypoints"]
    if not len(kp):
        return
    if replace:
        n_rec = len(kp.groupby(["subject", "session", "trial"]))
        raise InputError(f"{out}: --replace expected a dataset without keypoint recordings, found {n_rec} from ingest "
                         "keypoints (keypoints/, palm_pose/); --replace would drop their fingertips while keypoints/ keeps "
                         "them: write the RGB-D session into another dataset, or leave out --replace")
    clash = sorted(set(meta["subject"].astype(str)) & set(kp["subject"].astype(str)))
    if clash:
        raise InputError(f"{out}: expected subjects without keypoint recordings in the dataset, found subject {clash[0]} "
                         "from ingest keypoints (keypoints/, palm_pose/): its subjects row would no longer match its "
                         "keypoints; give the RGB-D session another --subject, or use another dataset")


def _continue_sample_numbers(meta: pd.DataFrame, out: Path) -> None:
    """Incremental ingest: a subject's new samples are numbered after the ones the dataset keeps for it,
    so (subject, sample) stays unique across runs."""
    from . import catalog, io

    frames = out / catalog.TABLES["frames"].path
    if not io.table_exists(frames):
        return
    old = io.read_table(frames, columns=["subject", "session", "trial", "sample"])
    if not len(old):
        return
    read = set(zip(meta["subject"].astype(str), meta["session"].astype(str), meta["trial"].astype(str)))
    kept = old[[k not in read for k in zip(old["subject"].astype(str), old["session"].astype(str), old["trial"].astype(str))]]
    top = kept.groupby(kept["subject"].astype(str))["sample"].max()
    for s, last in top.items():
        sel = (meta["subject"].astype(str) == s).to_numpy()
        meta.loc[sel, "sample"] += int(last) + 1


def _clouds(meta: pd.DataFrame, sample: int) -> dict[str, bytes]:
    import open3d as o3d

    from handpipe.stages.rgbd import frames as fr
    from handpipe.stages.rgbd.intrinsics import Intrinsics

    files = {}
    for _, row in meta[meta["sample"] == sample].iterrows():
        bgr, raw = fr.read_pair(row["color_path"], row["depth_path"])
        intr = Intrinsics(row["fx"], row["fy"], row["cx"], row["cy"], int(row["width"]), int(row["height"]))
        pc = fr.point_cloud(bgr, raw, intr, float(row["depth_scale"]))
        with tempfile.TemporaryDirectory() as td:
            p = os.path.join(td, "c.ply")
            o3d.io.write_point_cloud(p, pc)
            files[f"clouds/{row['subject']}_{row['trial']}_{int(row['frame']):06d}.ply"] = Path(p).read_bytes()
    return files
