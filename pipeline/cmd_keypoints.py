"""``handpipe ingest keypoints`` (3D hand keypoints → keypoints, palm_pose, fingertips, subjects tables) and
``handpipe fit hand-model`` (keypoints → 24-DoF human model joint angles).

The readers and maths are in ``stages/keypoints/``; this module parses options and hands the tables to
the runner.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from . import catalog, io, options, runner, ui
from .errors import InputError
from .paths import source_key

FORMATS = ("auto", "csv", "npy", "mediapipe", "dexycb", "interhand", "rhd", "coco")


def ingest_keypoints_cmd(
    paths: list[Path] = typer.Argument(..., help="Keypoint files or folders (DexYCB labels_*.npz, an InterHand2.6M "
                                                 "annotation triple, RHD/COCO JSON, MediaPipe JSON/CSV, CSV, .npy)."),
    out: Path = typer.Option(..., "--out", help="Dataset directory to write the tables into."),
    fmt: str = typer.Option("auto", "--format", help="auto, csv, npy, mediapipe, dexycb, interhand, rhd, coco, or a "
                            "format .json file (joint order, names, units: see docs/keypoints.md)."),
    units: Optional[str] = typer.Option(None, "--units", help="Coordinate units in the files: m or mm (default: the format's)."),
    frame: Optional[str] = typer.Option(None, "--frame", help="camera or world: the frame of the coordinates (CSV/npy), "
                                        "or the frame to express InterHand2.6M joints in (default: the format's)."),
    camera: Optional[Path] = typer.Option(None, "--camera", help="Camera file, JSON/YAML: intrinsics (fx, fy, cx, cy; e.g. "
                                          "DexYCB's <serial>_640x480.yml), kept in the keypoints table's metadata, and/or "
                                          "extrinsics R, t (m, world -> camera) that move world-frame keypoints into the camera frame."),
    subject: Optional[str] = typer.Option(None, "--subject", help="Subject id for sources that do not name one (default S01)."),
    session: Optional[str] = typer.Option(None, "--session", help="Session id (default 1)."),
    rate: Optional[float] = options.number(None, "--rate", gt=0, le=1e7, help="Frame rate, Hz, for sources without time stamps (t = frame / rate)."),
    hand: Optional[str] = typer.Option(None, "--hand", help="right or left: the side of every hand in the input "
                                       "(default: as the source says, right when it does not)."),
    hand_model: str = typer.Option("human24", "--model", help="Hand model the finger lengths are scaled from."),
    force: bool = typer.Option(False, "--force", help="Re-run even if inputs and parameters are unchanged."),
    replace: bool = typer.Option(False, "--replace", help="Replace the whole tables. Default: replace only the recordings "
                                 "(subject/session/trial) and subjects read now and keep the dataset's others."),
    wait: Optional[float] = options.wait(),
) -> None:
    """3D hand keypoints (trackers, public datasets) → keypoints, palm_pose, fingertips (hand frame, m), subjects and
    subjects/bones tables; rows without a usable hand go to quarantine/keypoints.parquet."""
    from handpipe.schemas import load_keypoint_layout
    from handpipe.stages.handmodel import load_hand
    from handpipe.stages.keypoints.formats import expand_paths, load_camera, read_keypoints
    from handpipe.stages.keypoints.ingest import build_tables

    if fmt not in FORMATS and not fmt.endswith(".json"):
        raise InputError(f"--format: expected one of {', '.join(FORMATS)} or a format .json file, found {fmt!r}")
    if units is not None and units not in ("m", "mm", "cm"):
        raise InputError(f"--units: expected m or mm, found {units!r}")
    if frame is not None and frame not in ("camera", "world"):
        raise InputError(f"--frame: expected camera or world, found {frame!r}")
    if hand is not None and hand not in ("right", "left"):
        raise InputError(f"--hand: expected right or left, found {hand!r}")
    if camera is not None and not camera.exists():
        raise InputError(f"{camera}: expected a camera file (--camera), found nothing there")
    layout = load_keypoint_layout()
    model = load_hand(hand_model)
    cam = load_camera(camera) if camera else None
    files = expand_paths(paths, "auto" if fmt.endswith(".json") else fmt)
    inputs = list(files)
    if fmt == "interhand" or any(str(f).endswith("_joint_3d.json") for f in files):
        from handpipe.stages.keypoints.formats import interhand_files
        inputs = [p for f in files for p in (interhand_files(f) if str(f).endswith("_joint_3d.json") else (f,))]
    if camera:
        inputs.append(camera)
    if fmt.endswith(".json"):
        inputs.append(Path(fmt))
    params = {"format": fmt, "units": units, "frame": frame, "subject": subject, "session": session, "rate": rate,
              "hand": hand, "model": hand_model, "camera": str(camera) if camera else None,
              "paths": [str(p) for p in paths], "replace": replace}
    read_files = {source_key(p) for p in inputs if p != camera and str(p) != fmt}   # the quarantine's sources read now

    def compute():
        rec, used = read_keypoints(files, fmt, layout, units=units, frame=frame, camera=cam)
        if rec.n == 0 and not rec.quarantine:
            raise InputError(f"{files[0]}: expected keypoint rows, found none")
        res = build_tables(rec, layout, model, subject=subject, session=session, hand=hand, rate=rate,
                           hand_model_name=hand_model)
        tables = res.tables
        q = tables["keypoints_quarantine"]
        if not len(tables["keypoints"]):
            reasons = q["reason"].value_counts()
            what = str(files[0]) if len(files) == 1 else f"{len(files)} files ({files[0]}, …)"
            raise InputError(f"{what}: expected frames with a usable hand, found all {len(q)} frames rejected "
                             f"({'; '.join(f'{n}× {r}' for r, n in reasons.head(2).items())}"
                             f"{'; …' if len(reasons) > 2 else ''}); nothing written (see docs/keypoints.md, Quarantine)")
        for t in ("keypoints", "keypoints_quarantine"):   # input files by their resolved path, as glove and rgbd name them
            tables[t]["source"] = [source_key(x) for x in tables[t]["source"]]
        for w in res.warnings:
            ui.warn(w)
        merge = _incremental(out, tables, res.recordings, read_files | set(q["source"]), replace)
        summary = dict(res.summary, formats=sorted(set(used.values())))
        meta = {"keypoints": {"camera": {**cam.intrinsics, "file": cam.source}}} if cam and cam.intrinsics else {}
        return runner.StageOutput(tables=tables, summary=summary, metadata=meta, replace=merge)

    r = runner.run_stage("ingest.keypoints", out, params, inputs, compute, force=force, log=ui.info)
    if not r.skipped:
        s = r.summary
        ui.out.print(f"{out}: {s['frames']} frames of {s['subjects']} subject(s) from {len(files)} file(s) "
                     f"({', '.join(s['formats'])}); {s['mirrored']} left hands mirrored; quarantined {s['quarantined']}; "
                     f"palm residual median {s['palm_residual_median_m'] * 1e3:.2f} mm; {r.seconds:.1f} s", soft_wrap=True)
        for t, unit, what in (("keypoints", "recording", "frames"), ("fingertips", "recording", "frames"),
                              ("subjects", "subject", "subjects")):
            m = r.merged.get(t)
            if m:
                ui.out.print(f"{t}: added {m['added']}, replaced {m['replaced']}, kept {m['kept']} {unit}(s) of the dataset "
                             f"({r.rows.get(t)} {what} in all; --replace replaces the whole tables)", soft_wrap=True)


def _incremental(out: Path, tables: dict, recordings: set[tuple[str, str, str]], sources: set[str],
                 replace: bool) -> dict[str, runner.Replace]:
    """How this run's tables join the dataset's (docs/datasets.md, Incremental ingest): the recordings read now
    replace their own rows of keypoints, palm_pose and fingertips, the subjects read now their rows of subjects and
    subjects/bones, the files read now their quarantine rows; the dataset's others are kept.  New samples of a
    subject are numbered after the ones the dataset keeps for it.  ``palm_pose``, ``fingertips`` and ``subjects``
    are shared with ``ingest rgbd``: a subject with RGB-D recordings (or ``--replace`` over any) is refused, as its
    subjects row (panel mount) and fingertips would no longer match its frames/ and markers/."""
    import numpy as np
    import pandas as pd

    pp_path = out / catalog.TABLES["palm_pose"].path
    old = (io.read_table(pp_path, columns=["subject", "session", "trial", "sample", "method"])
           if io.table_exists(pp_path) else pd.DataFrame(columns=["subject", "session", "trial", "sample", "method"]))
    for c in ("subject", "session", "trial"):
        old[c] = old[c].astype(str)
    rgbd = old[old["method"].astype(str) != "keypoints"]
    if len(rgbd):
        n_rec = len(rgbd.groupby(["subject", "session", "trial"]))
        if replace:
            raise InputError(f"{out}: --replace expected a dataset without RGB-D recordings, found {n_rec} from ingest rgbd "
                             f"(palm_pose/, frames/): replacing the whole tables would drop their fingertips and subjects rows "
                             f"while frames/ and markers/ keep them; nothing written (leave out --replace to add recordings)")
        clash = sorted(set(tables["subjects"]["subject"].astype(str)) & set(rgbd["subject"]))
        if clash:
            raise InputError(f"{out}: expected subjects without RGB-D recordings in the dataset, found subject {clash[0]} from "
                             f"ingest rgbd (frames/, palm_pose/): its subjects row and fingertips would no longer match its "
                             f"frames and markers; nothing written (give the keypoints another subject id: in the file's subject column, or --subject for "
                             "a file that names none; or use another dataset)",
                             param="subject")
    if replace:
        return {}
    kept = old[np.array([k not in recordings for k in zip(old["subject"], old["session"], old["trial"])], dtype=bool)]
    top = kept.groupby("subject")["sample"].max()
    for t in ("keypoints", "palm_pose", "fingertips"):
        df = tables[t]
        df["sample"] = df["sample"] + df["subject"].astype(str).map(top + 1).fillna(0).astype("int64").to_numpy()
    rec = runner.Replace(("subject", "session", "trial"), recordings, "recording")
    subj = runner.Replace(("subject",), {(str(x),) for x in tables["subjects"]["subject"]}, "subject")
    return {"keypoints": rec, "palm_pose": rec, "fingertips": rec, "subjects": subj, "subject_bones": subj,
            "keypoints_quarantine": runner.Replace(("source",), {(x,) for x in sources}, "source file")}


def fit_hand_model_cmd(
    inp: Path = typer.Option(..., "--in", help="Dataset with a keypoints table (handpipe ingest keypoints)."),
    model: str = typer.Option("human24", "--model", help="Hand model to fit (human24: the glove table's joints)."),
    smooth_hz: float = options.number(3.0, "--smooth-hz", ge=0, le=1e4, help="Low-pass cut-off (Hz) of the keypoints along each trial "
                                    "with a regular clock before the fit (0: off; single frames are never smoothed)."),
    rounds: int = options.number(2, "--rounds", ge=1, le=100, help="IK solves: 1 = fingers in the keypoint hand frame only; 2+ = then "
                               "all 21 keypoints on a floating palm (fits the hand frame too)."),
    max_iter: int = options.number(8, "--max-iter", ge=1, le=100_000, help="Solver iterations per finger group and solve (warm starts converge in 3-5)."),
    force: bool = typer.Option(False, "--force", help="Re-run even if inputs and parameters are unchanged."),
    wait: Optional[float] = options.wait(),
) -> None:
    """Joint angles of the subject-scaled 24-DoF hand model fitted to every frame's keypoints (batched IK, warm-started
    along each trial, limits kept): the hand_model table, glove-compatible (source = keypoints) with the fit residual."""
    from handpipe.schemas import load_keypoint_layout
    from handpipe.stages.handmodel import load_hand
    from handpipe.stages.keypoints.fit import FitSettings, fit_hand_model

    runner.hold_writer_lock(inp, log=ui.info)   # before the first read: it reads the snapshot it commits on top of
    kp_path = inp / catalog.TABLES["keypoints"].path
    if not io.table_exists(kp_path):
        raise InputError(f"{kp_path}: expected the keypoints table, found nothing (run handpipe ingest keypoints --out {inp} first)")
    hand = load_hand(model)
    layout = load_keypoint_layout()
    params = {"model": model, "smooth_hz": smooth_hz, "rounds": rounds, "max_iter": max_iter}

    def compute():
        kp = io.read_table(kp_path)
        sp = inp / catalog.TABLES["subjects"].path
        lengths = {}
        if io.table_exists(sp):
            sj = io.read_table(sp)
            lengths = {str(r["subject"]): {f: float(r[f"{f}_length_m"]) for f in hand.fingers if f"{f}_length_m" in sj.columns}
                       for _, r in sj.iterrows()}
        with ui.progress("hand-model frames", len(kp)) as bar:
            out, summary = fit_hand_model(kp, lengths, hand, FitSettings(smooth_hz=smooth_hz, rounds=rounds, max_iter=max_iter),
                                          layout, progress=bar.advance)
        for s in summary["unscaled_subjects"]:
            ui.warn(f"subject {s}: no finger lengths in the subjects table; fitted with the unscaled {model} model")
        return runner.StageOutput(tables={"hand_model": out}, summary=summary)

    r = runner.run_stage("fit.hand_model", inp, params, [], compute, force=force, input_tables=["keypoints", "subjects"],
                         log=ui.info)
    if not r.skipped:
        s = r.summary
        ui.out.print(f"{inp}: hand_model for {s['frames']} frames of {s['subjects']} subject(s) "
                     f"({s['trials_smoothed']} trials smoothed at {smooth_hz:g} Hz); keypoint residual median "
                     f"{s['residual_median_m'] * 1e3:.2f} mm, fingertip residual median {s['tip_residual_median_m'] * 1e3:.2f} mm "
                     f"(p95 {s['tip_residual_p95_m'] * 1e3:.2f} mm); {r.seconds:.1f} s", soft_wrap=True)
