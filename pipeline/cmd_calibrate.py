"""``handpipe fit sync`` (glove–camera clock alignment) and ``handpipe fit glove-calibration``
(per-subject glove sensor gains/offsets fitted from the camera fingertips).  See docs/calibration.md."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from . import catalog, io, options, runner, ui
from .errors import HandpipeError, InputError, SchemaError

SYNC_STAGE = "fit.sync"
CAL_STAGE = "fit.glove_calibration"


def _need(dataset: Path, table: str, hint: str):
    """The dataset's ``table``, read through its schema (a table of other columns is one line naming it and what
    is missing, not a KeyError deep inside a stage)."""
    p = dataset / catalog.TABLES[table].path
    if not io.table_exists(p):
        raise InputError(f"{dataset}: expected a {table}/ table, found none ({hint})")
    try:
        return io.read_table(p, catalog.TABLES[table].schema)
    except SchemaError as e:
        raise InputError(f"{e}; rewrite the table ({hint})") from None


def _lengths(dataset: Path) -> dict:
    from handpipe.stages.subjects import subject_lengths

    p = dataset / catalog.TABLES["subjects"].path
    return subject_lengths(io.read_table(p)) if io.table_exists(p) else {}


def fit_sync_cmd(
    dataset: Path = typer.Option(..., "--in", help="Dataset with glove/ (one continuous recording per session) and fingertips/ "
                                 "(RGB-D frames of the same sessions, t on the camera clock)."),
    max_offset: float = options.number(30.0, "--max-offset", gt=0, le=86400, help="Largest clock offset searched either way, seconds."),
    drift: bool = typer.Option(True, "--drift/--no-drift", help="Fit the clock drift (ppm) too; --no-drift fixes it at 0 (short sessions)."),
    force: bool = typer.Option(False, "--force", help="Re-run even if inputs and parameters are unchanged."),
    wait: Optional[float] = options.wait(),
) -> None:
    """Align the glove clock with the camera clock per session: t_glove = offset + (1 + drift·1e-6)·t_camera, from the
    cross-correlation of per-finger flexion (fingertip-to-base distance: camera fingertips vs FK of the glove), then robust
    refinement. Writes sync/sync.parquet; fit glove-calibration pairs glove and camera frames through it."""
    from handpipe.stages.sync import sync_sessions

    runner.hold_writer_lock(dataset, log=ui.info)   # the tables below are read holding the lock (docs/datasets.md)
    glove = _need(dataset, "glove", "run handpipe ingest glove first")
    tips = _need(dataset, "fingertips", "a session with no camera frames cannot be aligned: run handpipe ingest rgbd first")
    lengths = _lengths(dataset)
    params = {"max_offset": max_offset, "drift": drift}

    def compute() -> runner.StageOutput:
        df = sync_sessions(glove, tips, lengths, max_offset=max_offset, drift=drift, source=str(dataset / "fingertips"))
        return runner.StageOutput(tables={"sync": df}, summary={"sessions": df.to_dict("records")})

    res = runner.run_stage(SYNC_STAGE, dataset, params, [], compute, force=force,
                           input_tables=["glove", "fingertips", "subjects"], log=ui.info)
    for r in res.summary.get("sessions", []):
        if str(r["method"]).startswith("unobservable"):
            ui.warn(f"sync {r['subject']}/{r['session']} ({r['glove_trial']}): {r['method']}")
            continue
        drift = (f"drift {r['drift_ppm']:+.0f} ± {r['drift_se_ppm']:.0f} ppm" if r['drift_se_ppm'] == r['drift_se_ppm']
                 else "drift held at 0")
        ui.out.print(f"sync {r['subject']}/{r['session']} ({r['glove_trial']}): offset {r['offset_s'] * 1e3:+.1f} ± "
                     f"{r['offset_se_s'] * 1e3:.1f} ms, {drift}, "
                     f"score {r['score']:.3f} over {r['camera_frames']} camera frames ({r['method']})", soft_wrap=True)
    ui.out.print(f"dataset: {dataset}  (sync/sync.parquet)")


def _prior_calibrations(dataset: Path) -> dict[str, str]:
    """subject -> the calibration file ``ingest glove`` used for its raw readings (from the manifest)."""
    run = runner.last_run(dataset, "ingest.glove")
    out: dict[str, str] = {}
    for info in (run or {}).get("summary", {}).get("recording_info", []):
        if info.get("calibration_file"):
            out.setdefault(str(info["subject"]), str(info["calibration_file"]))
    return out


def _check_aligned(dataset: Path, sync_df, subjects: Optional[list[str]]) -> None:
    """At least one glove recording of the subjects to calibrate has a clock alignment, else one line with the count
    and a reason (a calibration from no camera frame would be the prior, written as a fit); a subject with none is a
    warning (its rows keep the prior: gain 1, offset 0)."""
    import numpy as np

    from handpipe.stages.glove.calibration_fit import unaligned_reason

    sel = sync_df if subjects is None else sync_df[sync_df["subject"].astype(str).isin(subjects)]
    ok = np.isfinite(sel["offset_s"].to_numpy(float))
    if not ok.any():
        why = list(dict.fromkeys(str(m).removeprefix("unobservable: ") for m in sel["method"]))
        raise InputError(f"{dataset / 'sync'}: no session could be aligned: {len(sel)} of {len(sel)} unobservable"
                         + (f"; e.g. {why[0]}" if why else "") + "; expected at least one glove recording with a clock "
                         "alignment (nothing was written; see handpipe fit sync and docs/calibration.md)")
    for subj, g in sel.groupby(sel["subject"].astype(str), sort=True):
        if not np.isfinite(g["offset_s"].to_numpy(float)).any():
            ui.warn(f"glove calibration {subj}: {unaligned_reason(g)}; its sensors keep the prior (gain 1, offset 0)")


def fit_glove_calibration_cmd(
    dataset: Path = typer.Option(..., "--in", help="Dataset with glove_sensors/, fingertips/, subjects/ and sync/ (run fit sync first)."),
    subject: Optional[list[str]] = typer.Option(None, "--subject", help="Subject(s) to calibrate (repeatable; default: every subject in sync/)."),
    sensors: Optional[str] = typer.Option(None, "--sensors", help="Comma-separated glove sensors to fit (layout names); the others keep the prior."),
    prior_gain_sd: float = options.number(0.2, "--prior-gain-sd", gt=0, le=10, help="Prior s.d. of each gain around 1 (the regularisation toward the prior calibration)."),
    prior_offset_deg: float = options.number(10.0, "--prior-offset-deg", gt=0, le=180, help="Prior s.d. of each offset around 0, degrees."),
    vision: str = typer.Option("auto", "--vision", help="Camera points to fit to: 'fingertips' (fingertips/, markers or keypoints), "
                               "'keypoints' (keypoints/: all 21 keypoints in the hand frame, which also see PIP and DIP), or "
                               "'auto' (keypoints/ when the dataset has it, else fingertips/)."),
    force: bool = typer.Option(False, "--force", help="Re-run even if inputs and parameters are unchanged."),
    wait: Optional[float] = options.wait(),
) -> None:
    """Fit each subject's glove calibration from the camera fingertips: per sensor a gain and offset on the prior calibration,
    so that FK of the subject-scaled human24 model through the glove matches the camera fingertips in the hand frame
    (robust least squares, regularised toward the prior). Writes glove_calibration/glove_calibration.parquet and, per
    subject, glove_calibration/<subject>.json for `handpipe ingest glove --calibration`."""
    import numpy as np

    from handpipe.stages.glove.calibration import load_calibration
    from handpipe.stages.glove.calibration_fit import compose, fit_subjects
    from handpipe.stages.glove.layouts import load_layout
    from handpipe.stages.glove.mapping import DEFAULT_MAPPING, load_mapping

    if vision not in ("auto", "fingertips", "keypoints"):
        raise HandpipeError(f"--vision: expected auto, fingertips or keypoints, found {vision!r}")
    runner.hold_writer_lock(dataset, log=ui.info)   # the tables below are read holding the lock (docs/datasets.md)
    sens_df = _need(dataset, "glove_sensors", "run handpipe ingest glove first")
    if vision == "auto":
        vision = "keypoints" if io.table_exists(dataset / catalog.TABLES["keypoints"].path) else "fingertips"
    tips = _need(dataset, vision, "a session with no camera frames cannot calibrate the glove: run handpipe ingest rgbd "
                 "(or ingest keypoints) first")
    points = "keypoints21" if vision == "keypoints" else "fingertips"
    sync_df = _need(dataset, "sync", "run handpipe fit sync first")
    lengths = _lengths(dataset)
    meta = io.table_metadata(dataset / catalog.TABLES["glove_sensors"].path).get("extra") or {}
    layouts = meta.get("glove_layouts") or []
    if len(layouts) != 1:
        raise InputError(f"{dataset / 'glove_sensors'}: expected recordings of one glove layout, found {layouts or 'none recorded'}")
    layout = load_layout(layouts[0])
    gmeta = io.table_metadata(dataset / catalog.TABLES["glove"].path).get("extra") or {}
    if isinstance(gmeta.get("mapping"), list):
        raise InputError(f"{dataset / 'glove'}: expected recordings of one sensor mapping, found {gmeta['mapping']} (re-ingest with one --mapping)")
    mapping = load_mapping(gmeta.get("mapping") or DEFAULT_MAPPING, layout)
    only = None
    if sensors:
        only = [s.strip() for s in sensors.split(",") if s.strip()]
        bad = [s for s in only if s not in layout.sensors]
        if bad:
            raise HandpipeError(f"--sensors: expected sensors of {layout.name} ({', '.join(layout.sensors[:4])}, ...), found {bad[0]!r}")
    subjects = list(subject) if subject else None
    known = set(sync_df["subject"].astype(str))
    for s in subjects or []:
        if s not in known:
            raise HandpipeError(f"--subject: expected a subject of {dataset / 'sync'} ({', '.join(sorted(known))}), found {s!r}")
    _check_aligned(dataset, sync_df, subjects)   # before anything is fitted or written
    priors = _prior_calibrations(dataset)
    params = {"subjects": subjects, "sensors": only, "prior_gain_sd": prior_gain_sd, "prior_offset_deg": prior_offset_deg,
              "priors": priors, "mapping": mapping.name, "vision": vision}

    def compute() -> runner.StageOutput:
        table, fits = fit_subjects(sens_df, tips, sync_df, lengths, layout.sensors, mapping.matrix, subjects=subjects,
                                   only_sensors=only, points=points, prior_gain_sd=prior_gain_sd, prior_offset_sd=float(np.deg2rad(prior_offset_deg)))
        files, notes, per = {}, [], []
        for subj, est in fits.items():
            entry = {"subject": subj, "frames": est.n_frames_, "observed": int(est.observed_.sum()), "vision": vision,
                     "fitted": int(np.isfinite(est.gain_se_).sum()),
                     "unobserved": [n for n, o in zip(layout.sensors, est.observed_) if not o],
                     "median_tip_error_before_m": est.error_before_, "median_tip_error_after_m": est.error_after_}
            if subj in priors and Path(priors[subj]).exists():
                cal = compose(load_calibration(priors[subj], layout), est.gain_, est.offset_)
                files[f"glove_calibration/{subj}.json"] = (json.dumps({"kind": "glove_calibration", "version": 1, **cal.to_dict()},
                                                                      indent=1) + "\n").encode()
                entry["calibration_file"] = f"glove_calibration/{subj}.json"
            else:
                notes.append(f"{subj}: no raw-reading calibration was used at ingest, so no calibration file is written "
                             "(the table's gains and offsets apply to its angles)")
            per.append(entry)
        return runner.StageOutput(tables={"glove_calibration": table}, files=files,
                                  summary={"subjects": per, "notes": notes},
                                  metadata={"glove_calibration": {"subjects": per, "layout": layout.name}})

    res = runner.run_stage(CAL_STAGE, dataset, params, [Path(p) for p in priors.values() if Path(p).exists()], compute,
                           force=force, input_tables=["glove_sensors", "glove", vision, "subjects", "sync"], log=ui.info)
    for e in res.summary.get("subjects", []):
        ui.out.print(f"glove calibration {e['subject']}: {e.get('fitted', e['observed'])} sensors fitted from {e['frames']} camera "
                     f"frames ({e.get('vision', 'fingertips')}), {e['observed']} of them observed to ±1 % / ±0.35°; "
                     f"median fingertip error {e['median_tip_error_before_m'] * 1e3:.1f} mm before -> "
                     f"{e['median_tip_error_after_m'] * 1e3:.1f} mm after"
                     + (f"; not observed (see the table's reason): {', '.join(e['unobserved'])}" if e["unobserved"] else "")
                     + (f"; -> {dataset / e['calibration_file']}" if e.get("calibration_file") else ""), soft_wrap=True)
    for n in res.summary.get("notes", []):
        ui.warn(n)
    ui.out.print(f"dataset: {dataset}  (glove_calibration/)")
