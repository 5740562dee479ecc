"""``handpipe fit retarget`` (fingertips → robot joints) and ``handpipe fit workspace`` (sampled fingertip clouds).

Reading inputs and writing tables happens here, through the runner; the stage is
``stages/retarget_table.retarget_table`` (maths in ``stages/retarget.py``) and ``stages/workspace.py``.
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Optional

import typer

from . import catalog, io, options, runner, ui
from .errors import HandpipeError, InputError
from .paths import is_path_component

if TYPE_CHECKING:  # for annotations only: the modules are imported inside the functions that use them
    import pandas as pd
    import pyarrow as pa

    from handpipe.stages.handmodel import HandModel



# --------------------------------------------------------------------------- inputs
MAX_WORKSPACE_SAMPLES = 10**7   # stages.workspace.MAX_SAMPLES (not imported here: the CLI starts without numpy)
CSV_INPUT = "input.csv.parquet"   # a CSV --fingertips / --keypoints file, converted in the staging area
CSV_TEXT_COLUMNS = ("subject", "session", "trial", "grasp", "object", "phase")   # ids and labels: text, as the file has them


def read_any_table(path: Path) -> pd.DataFrame:
    """A Parquet file/dataset (handpipe table or plain) or a CSV file."""
    import pandas as pd

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file not found")
    if path.suffix.lower() == ".csv":
        try:
            return pd.read_csv(path)
        except Exception as e:  # pandas raises many parser errors
            raise InputError(f"{path}: expected a CSV table, found a parse error: {e}") from e
    try:
        meta = io.table_metadata(path)
    except Exception:
        meta = {}
    if meta.get("schema"):
        return io.read_table(path)
    try:
        return pd.read_parquet(path)
    except Exception as e:
        raise InputError(f"{path}: expected a Parquet or CSV table, found an unreadable file ({e})") from e


def _check_parquet(path: Path) -> None:
    """A --fingertips / --keypoints file that is not CSV: a readable Parquet file (table or plain)."""
    try:
        io.table_metadata(path)
    except InputError:   # io's own one line (a truncated or corrupt Parquet file)
        raise
    except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a file that is no Parquet
        raise InputError(f"{path}: expected a Parquet or CSV table, found an unreadable file ({e})") from e


def _tips_facts(p: dict, source: str) -> dict:
    """What the fingertips stage needs to know about the whole table, from the plan's scan: the id and tip
    columns are checked on an empty frame of the table's columns (the errors of the whole-table check), the
    fingers with data, metres (not millimetres), the open-hand rows."""
    from handpipe.stages import retarget as rt
    from handpipe.stages.retarget_table import check_fingertips, check_tip_data

    empty = _empty_like(p)
    if "sample" not in empty.column_names and "frame" in empty.column_names:
        empty = empty.append_column("sample", empty.column("frame"))  # as each piece does: a keypoints table has frames
    empty, _ = check_fingertips(empty, source)
    cols = rt.tip_columns(empty)
    if not cols:
        raise InputError(f"{source}: expected fingertip columns {{finger}}_tip_x/_y/_z (m, hand frame) for at least one of "
                         f"thumb, index, middle, ring, little, found none")
    present = [f for f in cols if all(p["tip_present"].get(f"{f}_tip_{a}") for a in "xyz")]
    check_tip_data(source, p["rows"], cols, present)   # (the values themselves: checked by the plan's scan)
    return {"tip_fingers": present, "tip_columns": cols, "open_hand": p["open_hand"]}


def _empty_like(p: dict) -> pa.Table:
    """No rows, the input's columns and types (a pyarrow Table; partition columns as text)."""
    import pyarrow as pa

    files = p["files"]
    if not files:
        return pa.Table.from_pandas(io.read_table(p["root"]), preserve_index=False)
    # (Schema.empty_table and pa.array go through pyarrow's pandas shim, which imports pandas: 0.2-0.4 s)
    t = pa.Table.from_batches([], schema=io.read_schema(files[0]))
    for k in io.partition_keys(p["root"], files):
        if k not in t.column_names:
            t = t.append_column(k, pa.chunked_array([], pa.string()))
    return t


def _resolve_robot(robot: str, tips: Optional[str]) -> HandModel:
    from handpipe.stages.handmodel import HandModelError, load_hand
    from handpipe.stages.urdf_hand import load_with_tips

    if robot.lower().endswith((".urdf", ".xml", ".json")) and Path(robot).is_file():
        # the model file by its absolute path: the tables record it (robot_source) for the report and
        # `fit synergies`, which may run from another directory
        robot = str(Path(robot).resolve())
    _check_hand_name(robot, "--robot")
    if tips and not robot.lower().endswith((".urdf", ".xml")):
        raise InputError(f"--tips: fingertip links name links of a URDF hand, found --robot {robot}, whose fingertips "
                         "its model fixes (leave --tips out, or pass the robot's .urdf)", param="tips")
    try:
        hand = load_with_tips(robot, tips) if tips else load_hand(robot)
    except HandModelError:
        raise
    except Exception as e:
        raise HandpipeError(f"--robot {robot}: could not load the hand model ({e})") from e
    if not is_path_component(hand.name):   # it names the output file, retarget/<name>.parquet, workspace/<name>.parquet
        raise HandpipeError(f"--robot {robot}: expected a model name usable as a file name (no '/', not starting with '.'), "
                            f"found {hand.name!r}; rename the model in its file")
    return hand


def _check_hand_name(name: str, flag: str) -> None:
    """A hand flag's value: a shipped model's name or a model file (.urdf, .json, .yaml)."""
    from handpipe.schemas import DATA_FILE_SUFFIXES, shipped_names

    p = Path(name)
    if p.suffix.lower() in (*DATA_FILE_SUFFIXES, ".urdf", ".xml") or p.is_file() or name in shipped_names("hands"):
        return
    raise InputError(f"{flag} {name!r}: expected a shipped hand ({', '.join(shipped_names('hands'))}) or a model file "
                     "(.urdf, .json, .yaml)" + (", or auto / none" if flag == "--align" else ""),
                     param=flag.lstrip("-"))


# --------------------------------------------------------------------------- fit retarget
def retarget_cmd(
    dataset: Optional[Path] = typer.Option(None, "--in", help="Dataset directory: reads fingertips/ (RGB-D), else glove/ (FK of the subject-scaled human24), and subjects/. May be left out when --fingertips is given."),
    robot: str = typer.Option(..., "--robot", help="Robot hand: a shipped model (dexmart, modular3, modular3_parallel, modular6, dexco, human24), a model .json, or a .urdf file."),
    fingertips: Optional[Path] = typer.Option(None, "--fingertips", help="Fingertips table (Parquet or CSV): subject, sample [, session, trial, frame, grasp, object] and {finger}_tip_x/_y/_z in metres, hand frame."),
    method: str = typer.Option("dls", "--method", help="dls (damped least squares, default), clik (Jacobian-transpose CLIK of Ficuciello et al.) or joint-map (human24 joints → robot joints by a linear map; needs glove/)."),
    scale: bool = typer.Option(True, "--scale/--no-scale", help="Scale each robot finger's linear DH parameters to the subject's finger length (Ficuciello et al.): from subjects/ (or --subjects), else from open-hand frames of the fingertips table."),
    out: Optional[Path] = typer.Option(None, "--out", help="Dataset to write retarget/<robot>.parquet into (default: --in)."),
    tips: Optional[str] = typer.Option(None, "--tips", help="URDF only: fingertip link per human finger, e.g. thumb=link_15.0_tip,index=link_3.0_tip; the fingers not named keep the proposed links (leaf links; the command says which), FINGER=none leaves one out."),
    subjects: Optional[Path] = typer.Option(None, "--subjects", help="Subjects table (subject, thumb_length_m … little_length_m, metres), instead of the dataset's subjects/."),
    mapping: Optional[Path] = typer.Option(None, "--map", help="--method joint-map: mapping file (JSON robot_joint → {terms: {human24_joint: coefficient}, offset}); default: the shipped human24_to_<robot>.map.json."),
    tol: float = options.number(1e-3, "--tol", gt=0, le=1, help="Fingertip tolerance in metres: residual_m below it is reached = true. Default 0.001 m (1 mm)."),
    max_iter: Optional[int] = options.number(None, "--max-iter", ge=1, le=1_000_000, integer=True, help="Solver iterations per solve (default 200 for dls, 2000 for clik; clik retries at most 2 restarts)."),
    restarts: int = options.number(12, "--restarts", ge=0, le=10_000, help="Restarts (nearest workspace samples, then random in-limit starts) for frames that stop above 10 µm."),
    align: str = typer.Option("auto", "--align", help="Frame of the fingertips: auto (glove: human24; fingertips: the subjects table's hand_model, else human24) is moved onto the robot frame by matching the open hands at zero (Ficuciello et al.'s open-hand calibration); none: fingertips are already in the robot's hand frame; or a hand model name."),
    align_fingers: bool = typer.Option(False, "--align-fingers/--align-hand", help="--align-fingers: match the open hands finger by finger (each reference finger's base, open line and curl onto the robot finger's, lengths scaled) instead of one rigid transform for the hand (the default). For hands whose finger bases are laid out differently from the subject's, e.g. DEXMART vs human24 (docs/retarget.md)."),
    objective: str = typer.Option("position", "--objective", help="position (fingertips onto the robot's; offline data, default), vector (scaled wrist -> fingertip and other vectors of the retargeting config, Huber loss; hands of another size, teleoperation) or dexpilot (thumb-finger and wrist-tip vectors; close pinches are projected so they close). See docs/retargeting.md."),
    config: Optional[Path] = typer.Option(None, "--config", help="Retargeting config (YAML/JSON) whose fields override the robot's own (schemas/retarget/<robot>.json, or <urdf>.retarget.json from `hands add`): vectors, scaling, Huber delta, DexPilot distances and weights, smoothing step_weight and chunk."),
    keypoints: Optional[Path] = typer.Option(None, "--keypoints", help="21-keypoint table (Parquet/CSV: subject, [session, trial,] frame [, sample: default frame], J_x/J_y/J_z in metres, hand frame, canonical names wrist, thumb_cmc ... little_tip) as the input instead of fingertips: its tips are the targets, its other keypoints feed vector objectives."),
    smooth: bool = typer.Option(True, "--smooth/--no-smooth", help="Sequences (a frame column): couple neighbouring frames by the config's step regulariser (smoothing.step_weight) so redundant fingers do not jump between equivalent postures. --no-smooth: each frame on its own (position: the fastest, exact)."),
    lowpass_alpha: Optional[float] = options.number(None, "--lowpass", gt=0, le=1, help="Exponential low-pass filter of the joint trajectories, y = ALPHA*q + (1-ALPHA)*y_prev per trial (0 < ALPHA <= 1; 1 = off). Default off."),
    jobs: int = options.number(1, "--jobs", "-j", ge=0, le=4096, integer=True, help="Local worker processes, one recording each (0: one per CPU). The table is the same whatever the number."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Run the recordings on a Dask cluster: tcp://HOST:8786, "
                                            "or local:N for N local worker processes (default: $HANDPIPE_SCHEDULER, "
                                            "[runner] scheduler, else the local pool of --jobs). See docs/cluster.md."),
    force: bool = typer.Option(False, "--force", help="Re-run even if inputs and parameters are unchanged."),
    wait: Optional[float] = options.wait(),
) -> None:
    """Retarget human fingertips (or 21 keypoints) onto a robot hand by closed-loop IK; writes retarget/<robot>.parquet (radians, distances in m) and prints the fidelity summary."""
    from handpipe.stages import retarget_config as rt_config
    from handpipe.stages.handmodel import HandModelError, load_hand
    from handpipe.stages.urdf_hand import require_tip_links

    t0 = time.perf_counter()
    if method not in ("dls", "clik", "joint-map"):
        raise HandpipeError(f"--method: expected dls, clik or joint-map, found {method!r}")
    if keypoints is not None and fingertips is not None:
        raise HandpipeError("expected --fingertips FILE or --keypoints FILE, found both")
    if method == "joint-map" and (fingertips or keypoints) is not None:
        raise HandpipeError("--method joint-map maps glove joint angles: expected --in DATASET with glove/, not "
                            f"{'--fingertips' if fingertips is not None else '--keypoints'}")
    if dataset is None and fingertips is None and keypoints is None:
        raise HandpipeError("expected --in DATASET, --fingertips FILE or --keypoints FILE, found none of them")
    target_ds = out or dataset
    if target_ds is None:
        raise HandpipeError(f"{'--keypoints' if keypoints is not None else '--fingertips'} without --in: expected --out DATASET for retarget/<robot>.parquet")
    if dataset is not None and not dataset.is_dir():
        raise HandpipeError(f"{dataset}: expected a dataset directory, found nothing there")
    if objective not in rt_config.OBJECTIVES:
        raise HandpipeError(f"--objective: expected one of {', '.join(rt_config.OBJECTIVES)}, found {objective!r}")
    if method == "joint-map" and objective != "position":
        raise HandpipeError(f"--method joint-map maps joints directly: expected --objective position, found {objective!r}")
    fingertips = fingertips if keypoints is None else keypoints
    hand = _resolve_robot(robot, tips)
    if not tips:
        hand = rt_config.with_config_tips(hand)
    cfg = rt_config.load_config(hand, config)
    ctips = cfg.get("tips")
    if not tips and config is not None and isinstance(ctips, dict) and ctips and ctips != hand.meta.get("tips"):
        # fingertip links named by the --config file, as by a config beside the URDF (with_config_tips): exactly
        # those fingers
        if not str(hand.meta.get("file") or "").lower().endswith((".urdf", ".xml")):
            raise InputError(f"{config}: field tips: expected no tips for {hand.name}, whose fingertips its model "
                             "fixes (tips name links of a URDF hand)", param="config")
        try:
            hand = load_hand(str(hand.meta["file"]), tips=dict(ctips))
        except HandModelError as e:
            raise InputError(f"{config}: field tips: {e}", param="config") from e
        cfg = rt_config.load_config(hand, config)
    require_tip_links(hand)   # the check of `hands add`: a distal joint that moves no fingertip is refused with the fix
    name = hand.name
    if hand.meta.get("proposal"):
        ui.info(f"{name}: {hand.meta['proposal']}")

    runner.hold_writer_lock(target_ds, log=ui.info)   # the dataset is read below holding the lock (docs/datasets.md)
    input_files: list[Path] = []
    input_tables: list[str] = []
    if Path(robot).exists():
        input_files.append(Path(robot))
    input_files += [Path(p) for p in cfg["sources"][1:]]
    subj_df = None
    if subjects is not None:
        subj_df = read_any_table(subjects)
        input_files.append(subjects)
    elif dataset is not None and io.table_exists(dataset / catalog.TABLES["subjects"].path):
        subj_df = io.read_table(dataset / catalog.TABLES["subjects"].path)
        input_tables.append("subjects")
    lengths = {}
    if subj_df is not None:   # (pandas only with a subjects table: a fingertips input is read and solved without it)
        from handpipe.stages.subjects import check_subject_lengths

        lengths, subj_notes = check_subject_lengths(subj_df, str(subjects or dataset / catalog.TABLES["subjects"].path))
        if scale:
            for n in subj_notes:
                ui.warn(n)

    # the input is streamed piece by piece (pipeline/retarget_pieces.py): here only where it is
    source = ""
    tips_path: Optional[Path] = None     # a fingertips / keypoints table (a dataset's, or a Parquet file)
    tips_csv: Optional[Path] = None      # a CSV file of fingertips / keypoints: converted to Parquet batch by batch
    glove_path: Optional[Path] = None
    if method != "joint-map":
        if fingertips is not None:
            if not fingertips.exists():
                raise InputError(f"{fingertips}: file not found")
            if fingertips.suffix.lower() == ".csv":
                tips_csv = fingertips
            else:
                _check_parquet(fingertips)
                tips_path = fingertips
            input_files.append(fingertips)
            source = str(fingertips)
        elif io.table_exists(dataset / catalog.TABLES["fingertips"].path):
            tips_path = dataset / catalog.TABLES["fingertips"].path
            input_tables.append("fingertips")
            source = str(dataset / "fingertips")
        elif "keypoints" in catalog.TABLES and io.table_exists(dataset / catalog.TABLES["keypoints"].path):
            # a 21-keypoint table (ingest keypoints): its tips are the targets, its MCPs feed vector objectives
            tips_path = dataset / catalog.TABLES["keypoints"].path
            input_tables.append("keypoints")
            source = str(dataset / "keypoints")
    if tips_csv is None and tips_path is None:
        if dataset is None or not io.table_exists(dataset / catalog.TABLES["glove"].path):
            where = dataset or fingertips
            raise HandpipeError(f"{where}: expected a fingertips/ or glove/ table to retarget, found neither "
                                "(run `handpipe ingest rgbd` or `handpipe ingest glove` first, or pass --fingertips)")
        glove_path = dataset / catalog.TABLES["glove"].path
        input_tables.append("glove")
        source = str(dataset / "glove")

    ref_name = None
    if align == "auto":
        ref_name = "human24"
        if glove_path is None and subj_df is not None and "hand_model" in subj_df.columns:
            models = set(subj_df["hand_model"].dropna().astype(str))
            if len(models) == 1:
                ref_name = models.pop()
    elif align != "none":
        _check_hand_name(align, "--align")
        ref_name = align
    reference = load_hand(ref_name) if ref_name else None
    params = {"robot": name, "robot_source": hand.source, "tips": hand.meta.get("tips"), "method": method, "scale": scale,
              "tol": tol, "max_iter": max_iter, "restarts": restarts, "source": source, "align": ref_name,
              "align_fingers": bool(align_fingers and ref_name), "objective": objective, "smooth": smooth,
              "lowpass": lowpass_alpha, "config": {k: v for k, v in cfg.items() if k != "sources"}}

    njobs = (os.cpu_count() or 1) if jobs == 0 else max(1, jobs)
    sched = runner.resolve_scheduler(scheduler)

    def compute(ctx: runner.StageContext) -> runner.StageOutput:
        from handpipe.stages import retarget as rt
        from handpipe.stages import retarget_table as rtt

        from . import retarget_pieces as pieces

        kw = {}
        if glove_path is not None:
            p = pieces.plan(glove_path, tips=False)
            tasks = p["tasks"]
        else:
            path = tips_path
            if tips_csv is not None:
                # a CSV file streams like a Parquet table: converted batch by batch into the staging area (memory:
                # one batch), removed before the commit; its rows keep the file's order, so errors name its lines
                path = ctx.staging / CSV_INPUT
                io.csv_to_parquet(tips_csv, path, strings=CSV_TEXT_COLUMNS, floats=lambda c: c[-2:] in ("_x", "_y", "_z"))
            p = pieces.plan(path, tips=True, shown=source, csv=tips_csv is not None)
            tasks = p["tasks"]
            kw = _tips_facts(p, source)
        st = rtt.setup(hand, glove=glove_path is not None, source=source, lengths=lengths, scale=scale, method=method,
                       mapping=mapping, reference=reference, align_fingers=align_fingers, tol=tol, max_iter=max_iter,
                       restarts=restarts, objective=objective, config=cfg, smooth=smooth, lowpass_alpha=lowpass_alpha, **kw)
        kw = None
        # absolute paths: a worker of a cluster runs in another directory (on another host: the same shared filesystem)
        parts_dir = (ctx.staging / pieces.PARTS_DIR).resolve()
        parts_dir.mkdir(parents=True, exist_ok=True)
        src = {"root": Path(p["root"]).resolve(), "files": [Path(f).resolve() for f in p["files"]], "columns": p["columns"],
               "shown": source}
        n_ex = min(njobs, len(tasks)) or 1
        inline = n_ex == 1 and sched is None
        with ui.progress(f"retarget → {name} ({objective})", total=p["rows"]) as bar, \
                runner.partition_executor(n_ex, sched, len(tasks)) as ex:
            for t in tasks:
                t.update(setup=st, parts_dir=str(parts_dir), source=src, places=p.get("places") if glove_path is None else None)
                if inline:
                    t["progress"] = bar.advance   # in this process: the bar follows the solves
            results = runner.run_partitions(ex, pieces.run_task, tasks)
        info = rtt.merge_info([r["info"] for r in results])
        meta, notes = rtt.finish(st, info)
        final = ctx.table_root("retarget")
        parts = [Path(x) for r in results for x in r["parts"]]
        if parts:
            io.write_parts_as_file(parts, final, "retarget", meta)
        else:   # an input without rows: the empty table of one empty piece
            empty = _empty_like(p)
            table, _ = rtt.retarget_piece(st, empty.to_pandas() if glove_path is not None else empty)
            io.write_table(final, table, "retarget", meta, atomic=False)
        # the snapshot holds the table only: not the (emptied) pieces directory, not a converted CSV input
        parts_dir.rmdir()
        if tips_csv is not None:
            (ctx.staging / CSV_INPUT).unlink()
        summary = rt.retarget_summary_batches(pieces.summary_reader(final, list(rt.SUMMARY_COLUMNS)), st.fingers, tol,
                                              info["solve_s"], notes)
        summary["mirrored"] = meta["mirrored"]   # a left robot hand: the targets were mirrored (the note says why)
        return runner.StageOutput(staged={"retarget": final}, summary=summary)

    r = runner.run_stage("fit.retarget", target_ds, params, input_files, compute, force=force,
                         input_tables=input_tables if dataset is not None and target_ds == dataset else (),
                         path_vars={"robot": name}, key=name, log=ui.info)
    s = r.summary
    for n in s.get("notes", []):
        ui.warn(n)
    if not r.skipped:
        dt = time.perf_counter() - t0
        missing = s.get("frames_without_tips") or 0
        solved = s["frames"] - missing
        ui.out.print(f"retarget/{name}.parquet: {s['frames']} frames"
                     + (f" ({missing} without any fingertip: written as rows of NaN, not solved)" if missing else "")
                     + f", fingers {', '.join(s['fingers'])}; reached {s['reached']}/{solved}"
                     + (" frames with fingertips" if missing else "")
                     + (f"; fingertip residual median {s['median_residual_mm']:.4f} mm, p95 {s['p95_residual_mm']:.4f} mm" if s.get("median_residual_mm") is not None else "")
                     + (f"; solver {s['frames_per_s']:.0f} frames/s" if s.get("frames_per_s") else "")
                     + f"; {dt:.1f} s in all")
        fd = s.get("fidelity") or {}
        if fd:
            ui.out.print(f"fidelity ({objective}): {fd['within_tol'] * 100:.1f} % of "
                         + (f"the {solved} frames with fingertips" if missing else "frames")
                         + f" with every fingertip within {tol * 1e3:g} mm"
                         + (f"; objective error median {fd['objective_err_median_mm']:.2f} mm" if fd.get("objective_err_median_mm") is not None else "")
                         + ("; pinch distance error (robot - human) median " + ", ".join(f"{f} {v:.1f}" for f, v in fd["pinch_err_median_mm"].items()) + " mm" if fd.get("pinch_err_median_mm") else "")
                         + ("; direction cosine median " + ", ".join(f"{f} {v:.3f}" for f, v in fd["cos_median"].items()) if fd.get("cos_median") else ""))
    ui.out.print(str(r.outputs["retarget"]))


# --------------------------------------------------------------------------- fit workspace
def workspace_cmd(
    robot: str = typer.Option(..., "--robot", help="Robot hand: shipped model name, model .json or .urdf."),
    dataset: Optional[Path] = typer.Option(None, "--in", help="Dataset directory to write workspace/<robot>.parquet into."),
    out: Optional[Path] = typer.Option(None, "--out", help="Same as --in (dataset directory to write into)."),
    samples: int = options.number(20000, "--samples", ge=1, le=MAX_WORKSPACE_SAMPLES, help="Joint-space samples per finger (uniform in the limits); one row per sample and finger. Streamed: memory stays at one block of 65,536 samples."),
    grid: bool = typer.Option(False, "--grid", help="Per finger a regular grid over the joints of its chain, with about --samples points (at least 2 per joint), instead of uniform random samples."),
    seed: int = options.number(0, "--seed", ge=0, le=2**32 - 1, help="Random seed of the samples."),
    tips: Optional[str] = typer.Option(None, "--tips", help="URDF only: fingertip links, e.g. thumb=LINK,index=LINK; the fingers not named keep the proposed links, FINGER=none leaves one out."),
    force: bool = typer.Option(False, "--force", help="Re-run even if unchanged."),
    wait: Optional[float] = options.wait(),
) -> None:
    """Sample the joint space and write fingertip workspace points (m) with manipulability σ1 = 1/cond(J), σ2 = sqrt(det(J·Jᵀ))."""
    from handpipe.stages.urdf_hand import require_tip_links
    from handpipe.stages.workspace import iter_workspace, plan_workspace

    if dataset is not None and out is not None and Path(dataset).resolve() != Path(out).resolve():
        raise HandpipeError(f"expected one dataset to write workspace/<robot>.parquet into, found --in {dataset} and --out {out}")
    target = out or dataset
    flag = "--out" if out is not None else "--in"
    if target is None:
        raise HandpipeError("expected --in DATASET or --out DATASET to write workspace/<robot>.parquet")
    if target.exists() and not target.is_dir():
        raise HandpipeError(f"{flag} {target}: expected a dataset directory (to write workspace/<robot>.parquet into), "
                            f"found a file; pass the dataset's folder (e.g. {flag} {target.parent})")
    hand = _resolve_robot(robot, tips)
    require_tip_links(hand)   # as fit retarget: a distal joint that moves no fingertip is refused with the fix
    plan = plan_workspace(hand, samples, "grid" if grid else "uniform")   # before anything is computed
    for n in plan["notes"]:
        ui.warn(n)
    files = [Path(robot)] if Path(robot).exists() else []
    params = {"robot": hand.name, "samples": samples, "grid": grid, "seed": seed, "tips": hand.meta.get("tips")}

    def compute(ctx: runner.StageContext) -> runner.StageOutput:
        import numpy as np

        final = ctx.table_root("workspace")
        median: dict[str, float] = {}
        cur: dict[str, list] = {}   # σ1 of the finger being written (blocks come finger by finger): 8 bytes a sample

        def blocks():
            with ui.progress(f"workspace {hand.name}", total=plan["rows"]) as bar:
                for b in iter_workspace(hand, samples, seed, plan["method"]):
                    f = b["finger"].iloc[0]
                    cur.setdefault(f, []).append(b["sigma1"].to_numpy(copy=True))   # (a copy: not a view of the block)
                    bar.advance(len(b))
                    yield b
                    if sum(len(v) for v in cur[f]) == plan["fingers"][f]["samples"]:   # the finger's last block
                        median[f] = float(np.median(np.concatenate(cur.pop(f))))

        meta = {"robot": hand.name, "robot_source": hand.source, "method": plan["method"],
                "samples_per_finger": {f: p["samples"] for f, p in plan["fingers"].items()}, "notes": plan["notes"]}
        if grid:
            meta["grid_points_per_joint"] = {f: p["points_per_joint"] for f, p in plan["fingers"].items()}
        rows = io.write_blocks_as_file(blocks(), final, "workspace", meta)
        summ = {"rows": rows, "fingers": list(hand.fingers), "notes": plan["notes"],
                "sigma1_median": median}
        return runner.StageOutput(staged={"workspace": final}, summary=summ)

    r = runner.run_stage("fit.workspace", target, params, files, compute, force=force, path_vars={"robot": hand.name},
                         key=hand.name, log=ui.info)
    ui.out.print(str(r.outputs["workspace"]))
