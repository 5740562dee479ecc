"""``handpipe ingest glove``: CyberGlove recordings -> ``glove_sensors/``, ``glove/``, ``quarantine/glove.parquet``."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, List, Optional

import pandas as pd
import typer
from rich.table import Table

from handpipe.stages.glove import annotations as ann
from handpipe.stages.glove import formats as fmt
from handpipe.stages.glove.calibration import load_calibration
from handpipe.stages.glove.ingest import IngestResult, auto_layout, ingest_recording
from handpipe.stages.glove.layouts import load_layout
from handpipe.stages.glove.mapping import DEFAULT_MAPPING, load_mapping

from . import options, runner, ui
from .errors import HandpipeError, InputError, TooManyBadRows

STAGE = "ingest.glove"
# byte-progress callback of the running command (in-process runs only; worker processes report per file)
_PROGRESS: list = []
_SKIP_SUFFIXES = {".json", ".yaml", ".yml", ".cal", ".xml", ".md", ".py", ".toml", ".xmlskel", ".parquet", ".png", ".jpg", ".html"}


def discover(paths: list[Path], forced: str | None) -> list[tuple[Path, str, Path]]:
    """(file, format, root) for every recording in ``paths`` (directories searched recursively)."""
    out: list[tuple[Path, str, Path]] = []
    for p in paths:
        if not p.exists():
            raise InputError(f"{p}: expected a recording file or a directory, found nothing there")
        if p.is_file():
            f = forced or _detect(p)
            if f is None:
                if p.stat().st_size == 0:
                    raise InputError.at(p, None, "a glove recording", "an empty file")
                raise InputError.at(p, 1, f"a recording in one of the formats {', '.join(fmt.FORMATS)}",
                                    "an unrecognised file", "give --format")
            out.append((p, f, p.parent))
            continue
        for q in sorted(p.rglob("*")):
            if not q.is_file() or any(part.startswith(".") for part in q.relative_to(p).parts):
                continue
            if q.suffix.lower() in _SKIP_SUFFIXES or ann.is_annotation_file(q) or q.name == ann.TRIALS_SIDECAR:
                continue
            if q.stat().st_size == 0:
                raise InputError.at(q, None, "a glove recording", "an empty file")
            f = _detect(q)
            if f is None:
                with open(q, "rb") as fh:
                    binary = b"\0" in fh.read(4096)
                if binary:   # a damaged capture would otherwise vanish silently
                    ui.warn(f"skipped {q}: a binary file that does not start with CyberGlove serial records")
                else:
                    ui.detail(f"skipped {q} (not a glove recording)")
                continue
            out.append((q, forced or f, p))
    if not out:
        raise InputError(f"{', '.join(map(str, paths))}: expected glove recordings ({', '.join(fmt.FORMATS)}), found none")
    return out


def _detect(p: Path) -> str | None:
    try:
        return fmt.detect_format(p)
    except OSError as e:
        raise InputError.at(p, None, "a readable file", f"{type(e).__name__}: {e.strerror or e}") from e


def _read(path: Path, f: str, o: dict[str, Any], side: dict[str, Any]) -> list[fmt.RawRecording]:
    rate = o["rate"] or side.get("rate_hz")
    prog = _PROGRESS[0] if _PROGRESS else None
    if f == "graspdb":
        recs = [fmt.read_graspdb(path, progress=prog, threads=o.get("threads"))]
    elif f == "csv":
        recs = [fmt.read_delimited(path, rate=rate, time_column=o["time_column"], units="rad")]
    elif f == "serial":
        lay = o["layout"] or side.get("layout")
        n = load_layout(lay).n_sensors if lay and lay != "auto" else None
        recs = [fmt.read_serial_capture(path, n, rate=rate, progress=prog)]
    elif f == "mat":
        recs = fmt.read_mat(path, o["var"], rate=rate)
    else:
        raise InputError(f"{path}: expected --format one of auto, {', '.join(fmt.FORMATS)}, found {f!r}")
    units = o["units"] if o["units"] != "auto" else side.get("units")
    for r in recs:
        if units:
            r.units = units
        if r.n_rows == 0:
            raise InputError.at(path, None, "data rows", "none (empty recording)")
    return recs


def _sidecars(path: Path, root: Path, o: dict[str, Any]) -> dict[str, Any]:
    """Per-recording settings: recording sidecar <stem>.json over the trials CSV row."""
    trials_file = o["annotations"] if o["annotations"] and not _is_interval_file(Path(o["annotations"])) else None
    trials_file = Path(trials_file) if trials_file else ann.find_trials_sidecar(path, root)
    row: dict[str, Any] = {}
    if trials_file:
        t = ann.read_trials_sidecar(trials_file)
        row = dict(t.get(str(path.resolve())) or t.get(path.stem) or {})
        if not row and path.name in t and list(t).count(path.name) == 1:
            row = dict(t[path.name])
        if "rate_hz" in row:
            row["rate_hz"] = float(row["rate_hz"])
        row["_trials"] = str(trials_file)
    side = ann.read_recording_sidecar(path)
    row.update({k: v for k, v in side.items() if v is not None})
    named_by = side.get("_path") if side.get("calibration") else row.get("_trials")
    if row.get("calibration") and not o.get("allow_outside"):
        # a path written inside a data file is relative to that file and must stay in the input tree
        trees = [Path(root), path.parent] + ([Path(named_by).parent] if named_by else [])
        if not any(_inside(Path(row["calibration"]), t) for t in trees):
            raise InputError(f"{named_by or path}: expected a calibration file inside the input folder {root}, found a path "
                             f"leading outside it ({row['calibration']}); pass --allow-outside-paths if that is intended")
    if "rate_hz" in row:
        try:
            ok = not isinstance(row["rate_hz"], bool) and 0 < float(row["rate_hz"]) < float("inf")
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise InputError(f"{named_by or side.get('_path') or path}: expected rate_hz to be a positive finite number (Hz), "
                             f"found {row['rate_hz']!r}")
        row["rate_hz"] = float(row["rate_hz"])
    if "calibration" not in row:
        for d in (path.parent, *path.parent.parents):
            c = d / "calibration.json"
            if c.exists():
                row["calibration"] = str(c)
                break
            if d.resolve() == root.resolve():
                break
    return row


def _inside(p: Path, root: Path) -> bool:
    try:
        p.resolve().relative_to(root.resolve())
        return True
    except ValueError:
        return False


def process_file(task: dict[str, Any]) -> list[IngestResult]:
    """Read and ingest one input file (module level: runs in worker processes with --jobs)."""
    try:
        return _process_file(task)
    except OSError as e:  # unreadable file: one line, nothing written
        raise InputError.at(e.filename or task["path"], None, "a readable file", f"{type(e).__name__}: {e.strerror or e}") from e


def _process_file(task: dict[str, Any]) -> list[IngestResult]:
    path, f, root, o = Path(task["path"]), task["format"], Path(task["root"]), task["options"]
    side = _sidecars(path, root, o)
    if task.get("auto_format") and side.get("format") in fmt.FORMATS:
        f = side["format"]
    recs = _read(path, f, o, side)
    names = ann.parse_graspdb_name(path.stem) if f == "graspdb" else {}
    intervals_file = Path(o["annotations"]) if o["annotations"] and _is_interval_file(Path(o["annotations"])) else ann.find_interval_annotations(path)
    intervals = fmt.read_graspdb_annotations(intervals_file) if intervals_file else None
    out = []
    for rec in recs:
        lay_spec = o["layout"] or side.get("layout") or "auto"
        layout = auto_layout(rec) if lay_spec == "auto" else load_layout(lay_spec)
        if o["calibration"] and rec.units != "raw":
            raise InputError.at(path, None, "raw readings for --calibration", f"angles in {rec.units}",
                                "drop --calibration, or say --units raw")
        cal_path = o["calibration"] or side.get("calibration")
        cal = load_calibration(cal_path, layout) if cal_path and rec.units == "raw" else None
        sensors = cal.outputs if cal is not None else None
        mapping = load_mapping(o["mapping"] or DEFAULT_MAPPING, layout, sensors)
        trial = str(side.get("trial") or path.stem) + rec.meta.get("trial_suffix", "")
        subject = o["subject"] or side.get("subject") or rec.meta.get("subject") or names.get("subject") or "unknown"
        session = o["session"] or side.get("session") or names.get("session") or "1"
        labels = {k: side.get(k) or names.get(k) for k in ("grasp", "object")}
        if side.get("phase"):
            labels["phase"] = side["phase"]
        res = ingest_recording(rec, layout=layout, calibration=cal, mapping=mapping, subject=str(subject), session=str(session),
                               trial=trial, rate=o["rate"] or side.get("rate_hz"), intervals=intervals, labels=labels)
        res.info.update({"file": str(path), "format": f, "trial": trial, "subject": str(subject), "session": str(session),
                         "rows": res.n_rows, "quarantined": res.n_bad, "calibration_file": cal_path if cal is not None else None,
                         "annotations": str(intervals_file) if intervals_file else None})
        out.append(res)
    return out


def _is_interval_file(p: Path) -> bool:
    """An interval sidecar ('start end label') rather than a trials CSV (header with 'trial'/'file')."""
    if not p.exists():
        return False
    first = next((ln for ln in p.read_text(errors="replace").splitlines() if ln.strip() and not ln.lstrip().startswith("#")), "")
    head = [h.strip().lower() for h in first.split(",")]
    return not ("trial" in head or "file" in head)


def _sidecar_inputs(found: list[tuple[Path, str, Path]], allow_outside: bool = False) -> list[Path]:
    extra = set()
    for f, _, root in found:
        for c in (ann.find_interval_annotations(f), f.with_suffix(".json") if f.suffix else None, f.parent / ann.TRIALS_SIDECAR):
            if c is not None and c.exists() and c != f:
                extra.add(c)
        side = _sidecars(f, root, {"annotations": None, "allow_outside": allow_outside})
        for k in ("calibration", "_trials", "_path"):
            if side.get(k) and Path(side[k]).exists():
                extra.add(Path(side[k]))
    return sorted(extra)


def ingest_glove_cmd(
    paths: List[Path] = typer.Argument(..., help="Recording files or directories (searched recursively, with their sidecars)."),
    out: Path = typer.Option(..., "--out", help="Dataset directory to write (created if missing)."),
    format: str = typer.Option("auto", "--format", help="Input format: auto | graspdb | csv | serial | mat (auto: detected per file)."),
    layout: str = typer.Option("auto", "--layout", help="Glove layout: auto | cyberglove18 | cyberglove22 | FILE.json "
                               "(auto: from the channel count; 23-slot data whose DIPs are functions of PIPs is 18-sensor)."),
    calibration: Optional[Path] = typer.Option(None, "--calibration", help="Raw -> angle calibration for raw readings (serial, NinaPro): "
                                               "Shadow .yaml/.cal, GraspIt! .txt or handpipe .json. Default: the recording's sidecar."),
    mapping: Optional[Path] = typer.Option(None, "--mapping", help="Sensor -> 24-DoF model mapping JSON. Default: the built-in "
                                           "mapping_human24_default (schemas/gloves/)."),
    annotations: Optional[Path] = typer.Option(None, "--annotations", help="Interval annotations ('start end label', 1-based frames -> phase) "
                                               "or a trials CSV (trial, subject, session, grasp, object). Default: sidecars found next to each recording."),
    subject: Optional[str] = typer.Option(None, "--subject", help="Subject id for every recording (default: sidecar, file name su##, else 'unknown')."),
    session: Optional[str] = typer.Option(None, "--session", help="Session id (default: sidecar, GraspDB experiment ex##, else '1')."),
    rate: Optional[float] = typer.Option(None, "--rate", help="Sample rate in Hz for files without timestamps (serial, NinaPro, headerless CSV). "
                                         "Files with timestamps use their own."),
    var: Optional[str] = typer.Option(None, "--var", help=".mat: variable holding a samples x channels matrix (3-D: x subjects; cells: subjects x trials). "
                                      "Default: NinaPro 'glove'."),
    units: str = typer.Option("auto", "--units", help="Units of the values: auto | rad | deg | raw (auto: rad for GraspDB '-rad-', CSV and --var; "
                                                      "raw for serial, NinaPro and GraspDB '-raw-')."),
    time_column: Optional[str] = typer.Option(None, "--time-column", help="CSV: name or 0-based index of the time column in seconds "
                                              "(default: a header named t/time/timestamp)."),
    max_bad_fraction: float = typer.Option(0.01, "--max-bad-fraction", help="Fail (writing nothing) when more than this fraction of rows is quarantined."),
    jobs: int = typer.Option(1, "--jobs", "-j", help="Worker processes, one input file each (0: one per CPU)."),
    force: bool = typer.Option(False, "--force", help="Re-run even if inputs and parameters are unchanged."),
    replace: bool = typer.Option(False, "--replace", help="Replace the whole tables. Default: replace only the recordings "
                                 "(subject/session/trial) read now and keep the dataset's other recordings."),
    allow_outside_paths: bool = typer.Option(False, "--allow-outside-paths", help="Accept calibration paths in trials CSVs and "
                                             "recording sidecars that lead outside the input folder."),
) -> None:
    """Ingest CyberGlove recordings into a dataset: calibrated sensor angles (glove_sensors/, rad), the 24-DoF human
    model joints + wrist (glove/, rad, t in s), and rejected rows with reasons (quarantine/glove.parquet)."""
    if format != "auto" and format not in fmt.FORMATS:
        raise HandpipeError(f"--format: expected auto, {', '.join(fmt.FORMATS)}, found {format!r}")
    if units not in ("auto", "rad", "deg", "raw"):
        raise HandpipeError(f"--units: expected auto, rad, deg or raw, found {units!r}")
    if not 0 <= max_bad_fraction <= 1:
        raise HandpipeError(f"--max-bad-fraction: expected a fraction in [0, 1], found {max_bad_fraction}")
    if rate is not None and rate <= 0:
        raise HandpipeError(f"--rate: expected a positive sample rate in Hz, found {rate}")
    options.positive("--rate", rate, upper=1e7)
    options.int_range("--jobs", jobs, 0, 4096)
    if layout != "auto":
        load_layout(layout)  # fail early on a bad layout
    for flag, v in (("--calibration", calibration), ("--mapping", mapping), ("--annotations", annotations)):
        if v is not None and not v.is_file():
            raise InputError(f"{v}: expected the {flag} file, found nothing there")
    if fmt.avoid_hugepage_stalls():
        ui.detail("numpy huge-page madvise off (THP defrag would compact memory on every first touch)")
    found = discover(list(paths), None if format == "auto" else format)
    opts = {"layout": None if layout == "auto" else layout, "calibration": str(calibration.resolve()) if calibration else None,
            "mapping": str(mapping.resolve()) if mapping else None, "annotations": str(annotations.resolve()) if annotations else None,
            "subject": subject, "session": session, "rate": rate, "var": var, "units": units, "time_column": time_column,
            "allow_outside": allow_outside_paths}
    files = [p for p, _, _ in found]
    inputs = files + _sidecar_inputs(found, allow_outside_paths) + [Path(v) for v in (opts["calibration"], opts["mapping"], opts["annotations"]) if v]
    params = {**opts, "paths": [str(p.resolve()) for p in files], "formats": [f for _, f, _ in found], "max_bad_fraction": max_bad_fraction,
              "replace": replace}
    tasks = [{"path": str(p), "format": f, "root": str(r), "options": opts, "auto_format": format == "auto"} for p, f, r in found]
    njobs = (os.cpu_count() or 1) if jobs == 0 else max(1, jobs)
    if njobs > 1:
        opts["threads"] = 1   # processes already use the cores: no decoder threads on top

    def compute() -> runner.StageOutput:
        if njobs == 1 or len(tasks) == 1:
            # one process: a bar in MB, advanced block by block inside each file
            sizes = [Path(t["path"]).stat().st_size for t in tasks]
            with ui.progress("ingest glove (MB)", total=max(1, round(sum(sizes) / 1e6))) as bar:
                done = [0.0]

                def adv(nbytes: int) -> None:
                    done[0] += nbytes
                    bar.advance(nbytes / 1e6)

                _PROGRESS[:] = [adv]
                per_file = []
                try:
                    for t, size in zip(tasks, sizes):
                        before = done[0]
                        per_file.append(process_file(t))
                        bar.advance(max(0.0, size - (done[0] - before)) / 1e6)   # formats without block progress
                finally:
                    _PROGRESS.clear()
        else:
            with ui.progress("ingest glove (files)", total=len(tasks)) as bar:
                per_file = runner.map_partitions(process_file, tasks, njobs, progress=bar.advance)
        results = [r for rs in per_file for r in rs]
        rows = sum(r.n_rows for r in results)
        bad = sum(r.n_bad for r in results)
        if rows and bad / rows > max_bad_fraction:
            worst = next((r for r in results if len(r.quarantine)), None)
            first = f"; first: {worst.quarantine.iloc[0]['source']}:{worst.quarantine.iloc[0]['line']}: {worst.quarantine.iloc[0]['reason']}" if worst is not None else ""
            raise TooManyBadRows(f"{bad} of {rows} rows ({bad / rows:.2%}) are bad, more than --max-bad-fraction {max_bad_fraction:g}; "
                                 f"nothing written{first}")
        kept = [r for r in results if len(r.glove)]
        if not kept:
            raise InputError(f"{', '.join(map(str, paths))}: expected at least one valid frame, found none")
        one = len(kept) == 1   # a single recording needs no concatenation copy
        sensors = kept[0].sensors if one else pd.concat([r.sensors for r in kept], ignore_index=True, sort=False)
        glove = kept[0].glove if one else pd.concat([r.glove for r in kept], ignore_index=True, sort=False)
        qs = [r.quarantine for r in results if len(r.quarantine)]
        quarantine = pd.concat(qs, ignore_index=True) if qs else pd.DataFrame({"source": pd.Series(dtype=str), "line": pd.Series(dtype="int64"),
                                                                             "reason": pd.Series(dtype=str), "content": pd.Series(dtype=str)})
        per_rec = [{k: v for k, v in r.info.items()} for r in results]
        layouts = sorted({r.info["layout"] for r in results})
        meta_s = {"glove_layouts": layouts, "recordings": [{k: i[k] for k in ("trial", "layout", "calibration", "rate_hz")} for i in per_rec]}
        meta_g = {"mapping": str(mapping) if mapping else DEFAULT_MAPPING, "glove_layouts": layouts,
                  "estimated": {i["trial"]: i["estimated"] for i in per_rec}}
        summary = {"files": len(tasks), "recordings": len(results), "frames": int(len(glove)), "rows": int(rows), "quarantined": int(bad),
                   "recording_info": per_rec}
        merge = {}
        if not replace:   # incremental: the recordings read now replace their own rows, all others are kept
            recs = runner.Replace(("subject", "session", "trial"), {(i["subject"], i["session"], i["trial"]) for i in per_rec}, "recording")
            sources = {(str(t["path"]),) for t in tasks} | {(str(x),) for x in quarantine["source"].unique()}
            merge = {"glove_sensors": recs, "glove": recs, "glove_quarantine": runner.Replace(("source",), sources, "source file")}
        return runner.StageOutput(tables={"glove_sensors": sensors, "glove": glove, "glove_quarantine": quarantine},
                                  metadata={"glove_sensors": meta_s, "glove": meta_g}, summary=summary, replace=merge)

    res = runner.run_stage(STAGE, out, params, inputs, compute, force=force, log=ui.info)
    s = res.summary
    if ui.level() >= 1 and s.get("recording_info"):
        t = Table(title="glove recordings")
        for c, j in (("file", "left"), ("format", "left"), ("layout", "left"), ("subject", "left"), ("frames", "right"),
                     ("bad", "right"), ("rate Hz", "right"), ("s", "right")):
            t.add_column(c, justify=j)
        for i in s["recording_info"]:
            t.add_row(Path(i["file"]).name + (f" [{i['trial']}]" if i["trial"] != Path(i["file"]).stem else ""), i["format"], i["layout"],
                      i["subject"], str(i["frames"]), str(i["quarantined"]),
                      f"{i['rate_hz']:.2f}" if i.get("rate_hz") else "-", f"{i['duration_s']:.1f}")
        ui.console.print(t)
    if s:
        q = s.get("quarantined", 0)
        ui.out.print(f"glove: {s.get('frames')} frames from {s.get('recordings')} recording(s); "
                     f"quarantined {q} row(s) ({(q / s['rows'] if s.get('rows') else 0):.2%})"
                     + (f" -> {out / 'quarantine' / 'glove.parquet'}" if q else ""))
    m = res.merged.get("glove")
    if m:
        ui.out.print(f"glove: added {m['added']}, replaced {m['replaced']}, kept {m['kept']} recording(s) of the dataset "
                     f"({res.rows.get('glove')} frames in all; --replace replaces the whole table)")
    ui.out.print(f"dataset: {out}  (glove/, glove_sensors/, quarantine/glove.parquet, manifest.json)")


def register(groups: dict) -> None:
    groups["ingest"].command("glove")(ingest_glove_cmd)
