"""``handpipe simulate``: a recording session with known truth — glove logs, RGB-D frames, truth tables.

Layout of ``--out DIR`` (everything deterministic for a given ``--seed``)::

    DIR/
      README.md                    what is here (generated)
      simulation.json              parameters, subjects, the glove recovery bound per subject and joint
      glove/
        trials.csv                 one row per recording: file, trial, subject, session, grasp, object, task,
                                   format, rate_hz, calibration, layout
        graspdb/NN_ex01-rad-TTT-grasp-suSS.txt        GraspDB14 text (rad) + ..._annot-.txt phase intervals
        serial/suSS/suSS_NN_<object>-<task>.raw        raw CyberGlove serial records ('G' + sensor bytes + NUL)
                                                       + ..._annot-.txt phase intervals
        serial/suSS/calibration.json                   the subject's calibration (native matrix format)
      rgbd/suSS/                   handpipe RGB-D layout: frames.csv, intrinsics.json (depth_scale),
                                   camera_intrinsic.json (Open3D), color/*.png, depth/*.png (16-bit)
      truth/joints.parquet  grasps.parquet  subjects.parquet  rgbd_frames.parquet  palm_pose.parquet  markers.parquet

Subjects alternate between the two glove formats (S1, S3, S5, … GraspDB14 text;
S2, S4, … serial captures), as two labs would record them.  All files are built
in a temporary folder inside ``DIR`` and moved into place at the end, so a
failed run leaves nothing half-written.
"""
from __future__ import annotations

import csv
import json
import shutil
import uuid
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import typer

from handpipe.schemas import HUMAN24_JOINTS

from . import io, ui
from .errors import InputError
from .runner import handpipe_version

START = datetime(2026, 3, 2, 9, 0, 0)  # the simulated lab day (fixed: files must not depend on the clock)
TRIAL_GAP = 2.0  # s between trials of a session
TRUTH_TABLES = ("joints", "grasps", "subjects", "rgbd_frames", "palm_pose", "markers")


def parse_grasps(spec: str) -> list[tuple[str, str]]:
    """``default``, ``all`` or comma-separated ``object:task`` (or ``object`` for its first task)."""
    from handpipe.stages import grasp_synthesis as gs
    from handpipe.stages.simulate import DEFAULT_GRASPS

    spec = spec.strip()
    if spec in ("", "default"):
        return list(DEFAULT_GRASPS)
    if spec == "all":
        return [(o.name, t.name) for o in gs.OBJECTS.values() for t in o.tasks]
    out = []
    for item in spec.split(","):
        name, _, task = item.strip().partition(":")
        if name not in gs.OBJECTS:
            raise InputError(f"--grasps: expected object names from {', '.join(gs.OBJECTS)}, found {name!r}")
        obj = gs.OBJECTS[name]
        if task and task not in [t.name for t in obj.tasks]:
            raise InputError(f"--grasps: expected a task of {name} ({', '.join(t.name for t in obj.tasks)}), found {task!r}")
        out.append((name, task or obj.tasks[0].name))
    return out


def _parse_size(s: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise InputError(f"--image-size: expected WIDTHxHEIGHT (e.g. 320x240), found {s!r}") from None
    if not (16 <= w <= 640 and 16 <= h <= 480):
        raise InputError(f"--image-size: expected at most 640x480 (Kinect class) and at least 16x16, found {s!r}")
    return w, h


def _intervals(phase: np.ndarray) -> list[tuple[int, int, str]]:
    """Runs of equal phase labels as 1-based inclusive frame intervals."""
    change = np.flatnonzero(phase[1:] != phase[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(phase)]]) - 1
    return [(int(a) + 1, int(b) + 1, str(phase[a])) for a, b in zip(starts, ends)]


def _open3d_intrinsic(intr: dict[str, float]) -> dict[str, Any]:
    fx, fy, cx, cy = intr["fx"], intr["fy"], intr["cx"], intr["cy"]
    return {"width": intr["width"], "height": intr["height"], "intrinsic_matrix": [fx, 0.0, 0.0, 0.0, fy, 0.0, cx, cy, 1.0]}


def run_simulation(out: Path, n_subjects: int = 5, grasps: str = "default", seed: int = 0, rgbd: bool = True,
                   glove: int = 22, rate: float = 50.0, image_size: str = "320x240", jobs: int = 1,
                   faults: float = 0.0) -> dict[str, Any]:
    """Simulate a session into ``out``; returns the summary written to ``simulation.json``.

    ``jobs`` > 1 simulates subjects in that many worker processes (same files as ``jobs=1``);
    ``faults``: fraction of glove rows corrupted as real links do (truth ``joints.fault`` names them)."""
    from handpipe.stages.glove.layouts import load_layout

    if glove not in (18, 22):
        raise InputError(f"--glove: expected 18 or 22 sensors, found {glove}")
    if not (1 <= n_subjects <= 99):
        raise InputError(f"--subjects: expected 1 to 99 subjects, found {n_subjects}")
    if not (5.0 <= rate <= 500.0):
        raise InputError(f"--rate: expected a glove sampling rate of 5 to 500 Hz, found {rate}")
    if not (0.0 <= faults <= 0.2):
        raise InputError(f"--faults: expected a fraction of corrupted glove rows in [0, 0.2], found {faults}")
    width, height = _parse_size(image_size)
    pairs = parse_grasps(grasps)
    layout = load_layout(f"cyberglove{glove}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: expected a folder to write the session into (--out), found a file")
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / f".simulate-tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        summary = _simulate_into(tmp, n_subjects, pairs, seed, rgbd, layout, rate, width, height, jobs, faults)
        summary["parameters"]["grasps"] = grasps
        io.write_json_atomic(tmp / "simulation.json", summary)
        (tmp / "README.md").write_text(_readme(summary))
        # move into place: stale results of an earlier run are replaced as a whole
        for name in ("glove", "rgbd", "truth"):
            if not (tmp / name).exists() and (out / name).exists():
                shutil.rmtree(out / name)
        for p in sorted(tmp.iterdir()):
            io.replace_path(p, out / p.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return summary


def _simulate_subject(job: tuple) -> dict[str, Any]:
    """Everything of one subject (its own RNG stream, its own files): picklable, for a process pool."""
    from handpipe.stages import grasp_synthesis as gs
    from handpipe.stages import simulate as sim
    from handpipe.stages.glove import formats
    from handpipe.stages.glove.layouts import load_layout

    root, si, s, pairs, seed, rgbd, layout_name, rate, width, height, faults = job
    layout = load_layout(layout_name)
    model = s.model()
    rng = np.random.default_rng([seed, 7, si])
    grasps = [gs.synthesize_grasp(model, o, t) for o, t in pairs]
    fmt = "graspdb" if si % 2 == 0 else "serial"
    snum = int(s.id[1:]) if s.id[1:].isdigit() else si + 1
    sm = sim.make_sensor_model(model, layout, rng)
    bounds = {"format": fmt, "bound_rad": sim.recovery_bound(sm, layout), "rms_rad": sim.recovery_rms(sm, layout)}
    b_max, r_max = max(bounds["bound_rad"].values()), max(bounds["rms_rad"].values())
    out: dict[str, Any] = {"subject": s.id, "bounds": bounds, "trials_rows": [], "trials": [], "fmt_of": {}, "faults": {},
                           "grasp_extra": {}, "frames_rows": [], "pose_rows": [], "marker_rows": []}
    t_clock = 5.0  # s: the open-hand calibration shot comes first
    gdir = Path(root) / "glove"
    if fmt == "serial":
        (gdir / "serial" / f"su{snum:02d}").mkdir(parents=True, exist_ok=True)
        sm.calibration().save(gdir / "serial" / f"su{snum:02d}" / "calibration.json")
        cal_rel = f"serial/su{snum:02d}/calibration.json"
    else:
        (gdir / "graspdb").mkdir(parents=True, exist_ok=True)
        cal_rel = ""
    for gi, (g, (o, task)) in enumerate(zip(grasps, pairs)):
        if fmt == "graspdb":
            stem = f"{gi + 1:02d}_ex01-rad-{gi + 1:03d}-grasp-su{snum:02d}"
            rel = f"graspdb/{stem}.txt"
        else:
            stem = f"su{snum:02d}_{gi + 1:02d}_{o}-{task}"
            rel = f"serial/su{snum:02d}/{stem}.raw"
        tr = sim.simulate_trial(model, s, g, rate, rng, session="1", trial=stem, t0=t_clock,
                                jitter=sim.TIMESTAMP_JITTER if fmt == "graspdb" else 0.0)
        t_clock = float(tr.t[-1]) + TRIAL_GAP
        raw, angles = sim.glove_readings(tr, sm, rng)
        bad = sim.fault_frames(len(tr.t), faults, rng)
        if fmt == "graspdb":
            # the GraspDB clock: session start (START + one hour per subject) + the trial's session time
            start = START + timedelta(hours=si) + timedelta(seconds=float(tr.t[0]))
            formats.write_graspdb(gdir / rel, sim.to_slots(angles, layout), tr.t - tr.t[0], start, switch=1)
            if len(bad):
                data, kinds = sim.corrupt_text_lines((gdir / rel).read_bytes(), bad, rng)
                (gdir / rel).write_bytes(data)
        else:
            formats.write_serial_capture(gdir / rel, raw)
            if len(bad):
                data, kinds = sim.corrupt_serial_records((gdir / rel).read_bytes(), raw.shape[1], bad, rng)
                (gdir / rel).write_bytes(data)
        if len(bad):
            out["faults"][stem] = dict(zip(bad.tolist(), kinds))
        formats.write_graspdb_annotations(gdir / (rel.rsplit(".", 1)[0] + "_annot-.txt"), _intervals(tr.phase))
        out["trials_rows"].append({"file": rel, "trial": stem, "subject": s.id, "session": "1", "grasp": g.family or g.grasp_type,
                                   "object": g.object, "task": g.task, "format": fmt, "rate_hz": rate,
                                   "calibration": cal_rel, "layout": layout.name})
        out["fmt_of"][stem] = fmt
        out["grasp_extra"][stem] = {"format": fmt, "file": f"glove/{rel}", "glove": layout.name, "rate": rate,
                                    "bound_max": b_max, "rms_max": r_max}
        out["trials"].append(tr)
    if rgbd:
        _rgbd_subject(Path(root), s, snum, model, out["trials"], rng, width, height, sim,
                      out["frames_rows"], out["pose_rows"], out["marker_rows"])
    return out


def _simulate_into(root: Path, n_subjects, pairs, seed, rgbd, layout, rate, width, height, jobs: int,
                   faults: float = 0.0) -> dict[str, Any]:
    from handpipe.stages import simulate as sim
    from handpipe.stages.subjects import make_subjects, subjects_frame

    subjects = make_subjects(n_subjects, seed)
    (root / "glove").mkdir()
    tasks = [(root, si, s, pairs, seed, rgbd, layout.name, rate, width, height, faults) for si, s in enumerate(subjects)]
    results = []
    with ui.progress("simulating subjects", total=len(subjects)) as bar:
        if jobs <= 1 or len(tasks) == 1:
            for t in tasks:
                results.append(_simulate_subject(t))
                bar.advance()
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            # spawn: workers start clean (no forked Arrow/BLAS threads); each subject has its own RNG stream,
            # so the files do not depend on the number of workers
            with ProcessPoolExecutor(max_workers=min(jobs, len(tasks)), mp_context=mp.get_context("spawn")) as ex:
                for r in ex.map(_simulate_subject, tasks):
                    results.append(r)
                    bar.advance()
    trials_rows = [row for r in results for row in r["trials_rows"]]
    all_trials = [t for r in results for t in r["trials"]]
    fmt_of = {k: v for r in results for k, v in r["fmt_of"].items()}
    grasp_extra = {k: v for r in results for k, v in r["grasp_extra"].items()}
    fault_of = {k: v for r in results for k, v in r["faults"].items()}
    frames_rows = [row for r in results for row in r["frames_rows"]]
    bounds = {r["subject"]: r["bounds"] for r in results}
    with open(root / "glove" / "trials.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(trials_rows[0]))
        w.writeheader()
        w.writerows(trials_rows)
    truth = {
        "joints": sim.truth_joints_frame(all_trials, fmt_of, fault_of),
        "grasps": sim.truth_grasps_frame(all_trials, grasp_extra),
        "subjects": subjects_frame(subjects),
    }
    if rgbd:
        truth["rgbd_frames"] = pd.DataFrame(frames_rows)
        truth["palm_pose"] = pd.DataFrame([row for r in results for row in r["pose_rows"]])
        truth["markers"] = pd.DataFrame([row for r in results for row in r["marker_rows"]])
    (root / "truth").mkdir()
    for name, df in truth.items():
        _write_truth(root / "truth" / f"{name}.parquet", df, f"truth_{name}")
    return {
        "handpipe_simulation": 1,
        "handpipe_version": handpipe_version(),
        "parameters": {"subjects": n_subjects, "seed": seed, "rgbd": rgbd, "glove": layout.name, "rate_hz": rate,
                       "image_size": [width, height], "noise_counts": sim.NOISE_COUNTS,
                       "crosstalk_abduction": sim.CROSSTALK_ABD, "crosstalk_flexion": sim.CROSSTALK_FLEX,
                       "faults": faults},
        "grasps": [{"object": o, "task": t} for o, t in pairs],
        "counts": {"subjects": len(subjects), "trials": len(all_trials), "glove_frames": int(sum(len(t.t) for t in all_trials)),
                   "rgbd_frames": len(frames_rows), "corrupted_glove_rows": int(sum(len(v) for v in fault_of.values()))},
        "families": {k: int(v) for k, v in pd.Series([r["grasp"] for r in trials_rows]).value_counts().sort_index().items()},
        "recovery": {
            "doc": "ingest glove must recover each measured joint within bound_rad (quantisation 0.5 count + 6 sigma noise, "
                   "propagated through the calibration and the sensor->joint map); rms_rad is the expected RMS error",
            "subjects": bounds,
        },
    }


def _write_truth(path: Path, df: pd.DataFrame, schema_name: str) -> None:
    """A truth table with its schema (``pipeline.io``), encoded to keep sample data small: float columns
    byte-stream-split (their exact float64 values do not dictionary-compress), strings dictionary-encoded."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from handpipe.schemas import load_table_schema

    table = io.to_arrow(df, load_table_schema(schema_name))
    strings = [f.name for f in table.schema if pa.types.is_string(f.type)]
    floats = [f.name for f in table.schema if pa.types.is_floating(f.type)]
    pq.write_table(table, path, compression="zstd", compression_level=9, use_dictionary=strings,
                   use_byte_stream_split=floats or False)


def _rgbd_subject(root, s, snum, model, trials, rng, width, height, sim, frames_rows, pose_rows, marker_rows) -> None:
    from handpipe.pipeline.recordings import RecordingWriter
    from handpipe.stages.rgbd.intrinsics import Intrinsics
    from handpipe.stages.rgbd.markers import load_markers
    from handpipe.stages.rgbd.palm import rotation_to_quaternion

    markers = load_markers("default")
    intr = sim.camera_intrinsics(width, height)
    rec_rel = f"rgbd/su{snum:02d}"
    rec = root / rec_rel
    shots = sim.render_subject_frames(model, s, trials, rng, width, height, markers)
    by_trial = {t.trial: t for t in trials}
    with RecordingWriter(rec, Intrinsics(intr["fx"], intr["fy"], intr["cx"], intr["cy"], width, height, 1000.0), 1000.0) as w:
        for sh in shots:
            tr = by_trial.get(sh.trial)
            g = tr.grasp if tr is not None else None
            label = None if g is None else (g.family or g.grasp_type)
            i = w.write(sh.frame.color, sh.frame.depth, sh.t, subject=s.id, session="1", trial=sh.trial,
                        grasp=label, object=None if g is None else g.object, open_hand=sh.kind == "open_hand")
            row = {"subject": s.id, "session": "1", "recording": rec_rel, "frame": i, "t": sh.t, "kind": sh.kind,
                   "trial": sh.trial, "object": None if g is None else g.object, "grasp": label,
                   "color": f"color/{i:06d}.png", "depth": f"depth/{i:06d}.png"}
            row.update({j: float(v) for j, v in zip(HUMAN24_JOINTS, sh.q)})
            frames_rows.append(row)
            T = sh.frame.T_cam_hand
            qw, qx, qy, qz = rotation_to_quaternion(T[:3, :3])
            pose_rows.append({"subject": s.id, "session": "1", "recording": rec_rel, "frame": i,
                              "tx": T[0, 3], "ty": T[1, 3], "tz": T[2, 3], "qw": qw, "qx": qx, "qy": qy, "qz": qz})
            pts_cam = np.vstack([sh.frame.tips_cam, sh.frame.panel_cam])
            pts_hand = (pts_cam - T[:3, 3]) @ T[:3, :3]
            z = pts_cam[:, 2]
            u = intr["fx"] * pts_cam[:, 0] / z + intr["cx"]
            v = intr["fy"] * pts_cam[:, 1] / z + intr["cy"]
            labels = [f"{f}_tip" for f in model.fingers] + list(markers.panel_labels)
            for k, lab in enumerate(labels):
                marker_rows.append({"subject": s.id, "session": "1", "recording": rec_rel, "frame": i, "label": lab,
                                    "kind": "fingertip" if lab.endswith("_tip") else "panel",
                                    "x_cam": pts_cam[k, 0], "y_cam": pts_cam[k, 1], "z_cam": pts_cam[k, 2],
                                    "x_hand": pts_hand[k, 0], "y_hand": pts_hand[k, 1], "z_hand": pts_hand[k, 2],
                                    "u": u[k], "v": v[k], "visible": float(sh.frame.visible.get(lab, 0.0)),
                                    "in_image": bool(0 <= u[k] <= width - 1 and 0 <= v[k] <= height - 1 and z[k] > 0)})
    (rec / "camera_intrinsic.json").write_text(json.dumps(_open3d_intrinsic(intr), indent=1) + "\n")


def _readme(summary: dict[str, Any]) -> str:
    p, c = summary["parameters"], summary["counts"]
    fam = ", ".join(f"{k} {v}" for k, v in summary["families"].items())
    worst = max(max(b["bound_rad"].values()) for b in summary["recovery"]["subjects"].values())
    faults_flag = f" --faults {p['faults']:g}" if p["faults"] else ""
    return (
        "# Simulated recording session (handpipe simulate)\n\n"
        f"Generated by `handpipe simulate --subjects {p['subjects']} --seed {p['seed']} --glove {p['glove'][-2:]} "
        f"--rate {p['rate_hz']:g} --image-size {p['image_size'][0]}x{p['image_size'][1]}"
        f"{'' if p['rgbd'] else ' --no-rgbd'}{faults_flag}` "
        f"(handpipe {summary['handpipe_version']}); "
        "the same command with the same seed rewrites these files byte for byte.\n\n"
        f"- {c['subjects']} subjects (S1–S5: the published hand sizes of Ficuciello et al.; more are random), "
        f"{c['trials']} reach-to-grasp trials ({c['glove_frames']} glove frames), {c['rgbd_frames']} RGB-D frames.\n"
        f"- Trials per grasp label: {fam}.\n"
        + (f"- {c['corrupted_glove_rows']} glove rows are corrupted as real links do (truncated or garbled text lines, "
           "dropped bytes or bad terminators in serial records): `ingest glove` must quarantine exactly those "
           "(`fault` in `truth/joints.parquet`).\n" if c["corrupted_glove_rows"] else "") +
        "- `glove/`: GraspDB14-style text with `_annot-.txt` phase intervals (odd subjects) and raw CyberGlove serial "
        "captures with each subject's `calibration.json` (even subjects); `glove/trials.csv` lists every recording with "
        "its subject, grasp label, object, format, rate and calibration.\n"
        "- `rgbd/suNN/`: per subject an open-hand calibration frame (`open_hand = 1` in `frames.csv`) and one frame per "
        "grasp; colour PNG + 16-bit depth PNG (depth_scale in `intrinsics.json`; Open3D `camera_intrinsic.json` too).\n"
        "- `truth/`: the true joint angles of every glove frame (`joints`), the grasp decisions (`grasps`), subject hand "
        "sizes (`subjects`), and per RGB-D frame the joints, the hand pose in the camera (`palm_pose`) and every "
        "marker in camera and hand frames with its visibility (`markers`). SI units: m, rad, s.\n\n"
        f"Glove truth recovery: `ingest glove` should recover every measured joint within its bound in "
        f"`simulation.json` (largest: {np.rad2deg(worst):.2f} deg = 8-bit quantisation + 6 sigma of "
        f"{p['noise_counts']} count noise through calibration and mapping).\n"
    )


def simulate_cmd(
    out: Path = typer.Option(..., "--out", help="Folder to write the session into (created; glove/, rgbd/, truth/ inside are replaced)."),
    subjects: int = typer.Option(5, "--subjects", help="Number of subjects: S1–S5 have the hand sizes published by Ficuciello et al., more are random."),
    grasps: str = typer.Option("default", "--grasps", help="'default' (14 grasps spanning the five Cobos families), 'all', or comma-separated object[:task] names."),
    seed: int = typer.Option(0, "--seed", help="Random seed: the same seed writes identical files."),
    rgbd: bool = typer.Option(True, "--rgbd/--no-rgbd", help="Also render RGB-D frames (open hand + one per grasp)."),
    glove: int = typer.Option(22, "--glove", help="CyberGlove sensor count: 22 or 18 (no DIP sensors)."),
    rate: float = typer.Option(50.0, "--rate", help="Glove sampling rate, Hz."),
    image_size: str = typer.Option("320x240", "--image-size", help="RGB-D image size WIDTHxHEIGHT, pixels (≤ 640x480; fx = fy = 525·width/640 px)."),
    jobs: int = typer.Option(0, "--jobs", help="Worker processes (one subject each); 0: one per CPU. The files do not depend on it."),
    faults: float = typer.Option(0.0, "--faults", help="Fraction of glove rows corrupted like real links do (truncated/garbled text lines, "
                                 "dropped bytes/bad terminators in serial records); truth/joints.parquet 'fault' names them."),
) -> None:
    """Simulate a recording session with known truth: CyberGlove logs (GraspDB14 text and raw serial captures with
    calibrations), Kinect-like RGB-D frames with markers, and ground-truth tables (joint angles in rad, positions in m)."""
    import os

    s = run_simulation(out, subjects, grasps, seed, rgbd, glove, rate, image_size, jobs or os.cpu_count() or 1, faults)
    c = s["counts"]
    size = sum(p.stat().st_size for p in Path(out).rglob("*") if p.is_file())
    ui.out.print(f"{out}: {c['subjects']} subjects, {c['trials']} trials ({c['glove_frames']} glove frames), "
                 f"{c['rgbd_frames']} RGB-D frames, {size / 1e6:.1f} MB", soft_wrap=True)


def register(groups: dict) -> None:
    groups["app"].command("simulate")(simulate_cmd)
