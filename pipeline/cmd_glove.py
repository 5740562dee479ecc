"""``handpipe ingest glove``: CyberGlove recordings -> ``glove_sensors/``, ``glove/``, ``quarantine/glove.parquet``."""
from __future__ import annotations

import os
from pathlib import Path
from typing import List, Optional

import typer

from . import glove_partitions as parts
from . import io, options, runner, ui
from .errors import HandpipeError, InputError, TooManyBadRows
from .paths import source_key

STAGE = "ingest.glove"
MIN_CHUNK_MB = 0.1   # smaller chunks only add tasks (a 236 MB file in 1 kB chunks: 236,000 tasks, ~25 min)
_SKIP_SUFFIXES = {".json", ".yaml", ".yml", ".cal", ".xml", ".md", ".py", ".toml", ".xmlskel", ".parquet", ".png", ".jpg", ".html"}


def discover(paths: list[Path], forced: str | None) -> list[tuple[Path, str, Path]]:
    """(file, format, root) for every recording in ``paths`` (directories searched recursively)."""
    from handpipe.stages.glove import annotations as ann
    from handpipe.stages.glove import formats as fmt

    out: list[tuple[Path, str, Path]] = []
    skipped: list[str] = []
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
                # always a warning (also with -q): a damaged recording must never vanish silently from a folder
                what = "a binary file that does not start with CyberGlove serial records" if binary else \
                    f"not a glove recording in any of the formats {', '.join(fmt.FORMATS)}"
                skipped.append(f"skipped {q}: {what} (give --format to read it as one, or move it out of {p})")
                continue
            out.append((q, forced or f, p))
    if not out:
        also = f" (skipped {len(skipped)} file(s) that are no recording, e.g. {skipped[0].split(': ', 1)[0][8:]}; " \
               "give --format to read them as one)" if skipped else ""
        raise InputError(f"{', '.join(map(str, paths))}: expected glove recordings ({', '.join(fmt.FORMATS)}), found none{also}")
    for w in skipped:
        ui.warn(w)
    return out


def _detect(p: Path) -> str | None:
    from handpipe.stages.glove import formats as fmt

    try:
        return fmt.detect_format(p)
    except OSError as e:
        raise InputError.at(p, None, "a readable file", f"{type(e).__name__}: {e.strerror or e}") from e


SLOWEST_GLOVE_HZ = 1.0   # CyberGloves sample at 10-150 Hz: timestamps a second or more apart are not seconds


def unit_warnings(recs: list[dict]) -> None:
    """A warning per recording whose angles look like degrees read as rad, or whose timestamps look like milliseconds,
    and per annotation file with an interval past the recording's end or intervals that overlap."""
    for m in recs:
        i = m["info"]
        d = i.get("looks_like_degrees")
        if d:
            ui.warn(f"{i['file']}: {d['rows']} of {m['n_rows']} rows have angles beyond ±2π rad (up to {d['max']:g}), quarantined: "
                    f"the values look like degrees read as rad; pass --units deg")
        iv = m.get("intervals")
        n_frames = m["n_rows"] + m["n_bad"]
        if iv and iv["last_end"] > n_frames:
            ui.warn(f"{iv['file']}: an interval ends at frame {iv['last_end']}, past the last frame ({n_frames}) of "
                    f"{i['file']}: is it this recording's annotation file?")
        for a1, b1, a2, b2 in (iv or {}).get("overlaps", []):
            ui.warn(f"{iv['file']}: intervals {a1}-{b1} and {a2}-{b2} overlap: their shared frames take the label of the "
                    "one listed later")
        rate = i.get("rate_hz")
        if i.get("format") == "csv" and i.get("has_time") and rate and rate < SLOWEST_GLOVE_HZ:
            ui.warn(f"{i['file']}: the time column steps {1 / rate:g} per frame ({rate:.3g} Hz, {i.get('duration_s', 0):g} s in all): "
                    f"it looks like milliseconds read as seconds; pass --time-units ms")


def summarise_sensors(recordings: list[dict]) -> dict:
    """glove_sensors/'s table-level metadata from its per-recording records (on write and after a merge)."""
    return {"glove_layouts": sorted({r["layout"] for r in recordings})}


def summarise_glove(recordings: list[dict]) -> dict:
    """glove/'s table-level metadata: layouts, the mapping (a list when recordings used different ones),
    and the joints each trial only estimates."""
    maps = sorted({r["mapping"] for r in recordings})
    return {"glove_layouts": sorted({r["layout"] for r in recordings}), "mapping": maps[0] if len(maps) == 1 else maps,
            "estimated": {r["trial"]: r["estimated"] for r in recordings}}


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
    rate: Optional[float] = options.number(None, "--rate", gt=0, le=1e7, help="Sample rate in Hz for files without timestamps (serial, NinaPro, headerless CSV). "
                                         "Files with timestamps use their own."),
    var: Optional[str] = typer.Option(None, "--var", help=".mat: variable holding a samples x channels matrix (3-D: x subjects; cells: subjects x trials). "
                                      "Default: NinaPro 'glove'."),
    units: str = typer.Option("auto", "--units", help="Units of the values: auto | rad | deg | raw (auto: rad for GraspDB '-rad-', CSV and --var; "
                                                      "raw for serial, NinaPro and GraspDB '-raw-')."),
    time_column: Optional[str] = typer.Option(None, "--time-column", help="CSV: name or 0-based index of the time column in seconds "
                                              "(default: a header named t/time/timestamp)."),
    time_units: str = typer.Option("s", "--time-units", help="CSV: units of the time column: s | ms (milliseconds, divided by 1000)."),
    max_bad_fraction: float = options.number(0.01, "--max-bad-fraction", ge=0, le=1, help="Fail (writing nothing) when more than this fraction of rows is quarantined."),
    jobs: int = options.number(1, "--jobs", "-j", ge=0, le=4096, help="Local worker processes, one file or chunk each (0: one per CPU)."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Run the partitions on a Dask cluster: tcp://HOST:8786, "
                                            "or local:N for N local worker processes (default: $HANDPIPE_SCHEDULER, "
                                            "[runner] scheduler, else the local pool of --jobs). See docs/cluster.md."),
    chunk_mb: float = options.number(32.0, "--chunk-mb", ge=0, le=1e6, help="GraspDB and serial files larger than this (MB) are split into chunks "
                                   "of equal size, at most this (at line / record boundaries), ingested in parallel (0: one task per file; else at least 0.1)."),
    force: bool = typer.Option(False, "--force", help="Re-run even if inputs and parameters are unchanged."),
    replace: bool = typer.Option(False, "--replace", help="Replace the whole tables. Default: replace only the recordings "
                                 "(subject/session/trial) read now and keep the dataset's other recordings."),
    allow_outside_paths: bool = typer.Option(False, "--allow-outside-paths", help="Accept calibration paths in trials CSVs and "
                                             "recording sidecars that lead outside the input folder."),
    wait: Optional[float] = options.wait(),
) -> None:
    """Ingest CyberGlove recordings into a dataset: calibrated sensor angles (glove_sensors/, rad), the 24-DoF human
    model joints + wrist (glove/, rad, t in s), and rejected rows with reasons (quarantine/glove.parquet)."""
    runner.prehash(paths)   # the recording files named: hashed while the rest starts up
    from handpipe.stages.glove import formats as fmt
    from handpipe.stages.glove import sources
    from handpipe.stages.glove.layouts import load_layout
    from handpipe.stages.glove.mapping import DEFAULT_MAPPING

    if format != "auto" and format not in fmt.FORMATS:
        raise HandpipeError(f"--format: expected auto, {', '.join(fmt.FORMATS)}, found {format!r}")
    if time_units not in ("s", "ms"):
        raise HandpipeError(f"--time-units: expected s or ms, found {time_units!r}")
    if units not in ("auto", "rad", "deg", "raw"):
        raise HandpipeError(f"--units: expected auto, rad, deg or raw, found {units!r}")
    if 0 < chunk_mb < MIN_CHUNK_MB:
        raise HandpipeError(f"--chunk-mb: expected 0 (one task per file) or at least {MIN_CHUNK_MB:g} (MB), found {chunk_mb:g}")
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
    if time_units != "s":   # only then: the parameters (and skip-if-unchanged) of every earlier run stay the same
        opts["time_units"] = time_units
    files = [p for p, _, _ in found]
    inputs = files + sources.sidecar_inputs(found, allow_outside_paths) + [Path(v) for v in (opts["calibration"], opts["mapping"], opts["annotations"]) if v]
    runner.prehash(inputs)
    params = {**opts, "paths": [str(p.resolve()) for p in files], "formats": [f for _, f, _ in found], "max_bad_fraction": max_bad_fraction,
              "replace": replace}
    njobs = (os.cpu_count() or 1) if jobs == 0 else max(1, jobs)
    sched = runner.resolve_scheduler(scheduler)
    if njobs > 1 or sched:
        opts["threads"] = 1   # processes already use the cores: no decoder threads on top
    tasks = parts.plan(found, opts, format == "auto", int(chunk_mb * 1e6))

    def compute(ctx: runner.StageContext) -> runner.StageOutput:
        # what every task imports, imported once here: the local pool's workers fork from this process and share it
        import pyarrow.parquet  # noqa: F401

        import handpipe.stages.glove.ingest  # noqa: F401

        for t in tasks:
            t["ctx"] = ctx
        with ui.progress("ingest glove (parts)", total=len(tasks)) as bar, \
                runner.partition_executor(njobs, sched, len(tasks)) as ex:
            results = parts.ingest(tasks, ex, progress=bar.advance, runner_mod=runner)
        recs = parts.merge_recordings(tasks, results)
        unit_warnings(recs)   # before a --max-bad-fraction failure: they usually explain it
        rows = sum(m["n_rows"] for m in recs)
        bad = sum(m["n_bad"] for m in recs)
        quarantine = parts.quarantine_table(recs)
        if rows and bad / rows > max_bad_fraction:
            q0 = quarantine.slice(0, 1).to_pylist()[0] if len(quarantine) else None
            first = f"; first: {q0['source']}:{q0['line']}: {q0['reason']}" if q0 else ""
            raise TooManyBadRows(f"{bad} of {rows} rows ({bad / rows:.2%}) are bad, more than --max-bad-fraction {max_bad_fraction:g}; "
                                 f"nothing written{first}")
        frames = sum(m["info"]["frames"] for m in recs)
        if not frames:
            raise InputError(f"{', '.join(map(str, paths))}: expected at least one valid frame, found none")
        per_rec = [m["info"] for m in recs]
        map_name = str(mapping) if mapping else DEFAULT_MAPPING
        rec_s = [{k: i[k] for k in ("trial", "layout", "calibration", "rate_hz")} for i in per_rec]
        rec_g = [{"trial": i["trial"], "layout": i["layout"], "mapping": map_name, "estimated": i["estimated"]} for i in per_rec]
        meta_s = {"recordings": rec_s, **summarise_sensors(rec_s)}
        meta_g = {"recordings": rec_g, **summarise_glove(rec_g)}
        cols = parts._union_columns(results)
        for t, meta in (("glove_sensors", meta_s), ("glove", meta_g)):
            io.remove_stray_temps(ctx.table_root(t))
            io.write_common_metadata(ctx.table_root(t), t, cols[t], meta)
        summary = {"files": len(found), "recordings": len(recs), "frames": int(frames), "rows": int(rows), "quarantined": int(bad),
                   "recording_info": per_rec}
        merge = {}
        if not replace:   # incremental: the recordings read now replace their own rows, all others are kept
            keys = {(i["subject"], i["session"], i["trial"]) for i in per_rec}
            srcs = {(source_key(t["path"]),) for t in tasks} | {(str(x),) for x in set(quarantine.column("source").to_pylist())}
            merge = {"glove_sensors": runner.Replace(("subject", "session", "trial"), keys, "recording", summarise_sensors),
                     "glove": runner.Replace(("subject", "session", "trial"), keys, "recording", summarise_glove),
                     "glove_quarantine": runner.Replace(("source",), srcs, "source file")}
        hashes = {t: {k: v for r in results for k, v in r["part_hashes"].get(t, {}).items()} for t in parts.TABLES}
        return runner.StageOutput(tables={"glove_quarantine": quarantine}, staged={t: ctx.table_root(t) for t in parts.TABLES},
                                  summary=summary, replace=merge, staged_hashes=hashes)

    res = runner.run_stage(STAGE, out, params, inputs, compute, force=force, log=ui.info)
    s = res.summary
    if ui.level() >= 1 and s.get("recording_info"):
        from rich.table import Table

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
