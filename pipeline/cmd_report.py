"""``handpipe report --in DATASET``: a Rerun recording (.rrd) and a static HTML report of whatever the dataset holds.

Reading tables and writing the report files happens here; the logging and the
figures are in ``stages/viz_rerun.py`` and ``stages/report_html.py``.  Missing
tables are reported as missing, never an error.  Both outputs are written to a
temporary sibling and renamed into place.
"""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

import typer

from . import catalog, io, options, runner, ui
from .cmd_catalog import dataset_summary, unreadable_reason
from .errors import HandpipeError

if TYPE_CHECKING:  # for annotations only: the modules are imported inside the functions that use them
    import pandas as pd

DEFAULT_RRD = "report/handpipe.rrd"
DEFAULT_HTML = "report/html"

# tables with one value per dataset (not per robot/fit); read whole
_PLAIN = ("glove", "frames", "markers", "palm_pose", "fingertips", "subjects", "glove_quarantine", "rgbd_quarantine",
          "sync", "glove_calibration", "keypoints")
_FIT_TABLES = ("synergies", "synergy_weights", "synergy_ranges", "synergy_trajectories", "joint_ranking", "shm",
               "shm_constraints")


def _columns(path: Path) -> list[str]:
    import pyarrow.parquet as pq

    files = [path] if path.is_file() else sorted(path.rglob("*.parquet"))
    names = list(pq.read_schema(files[0]).names)
    # hive partition columns are in the directory names, not the files
    if path.is_dir():
        for part in files[0].relative_to(path).parts[:-1]:
            if "=" in part:
                names.append(part.split("=", 1)[0])
    return names


def _filters(path: Path, subjects: list[str] | None, trials: list[str] | None) -> list | None:
    cols = _columns(path)
    flt = []
    if subjects and "subject" in cols:
        flt.append(("subject", "in", list(subjects)))
    if trials and "trial" in cols:
        flt.append(("trial", "in", list(trials)))
    return flt or None


def read_selected(path: Path, subjects: list[str] | None, trials: list[str] | None) -> pd.DataFrame:
    """Read a table, keeping only the selected subjects/trials when it has those columns (pushed down to Parquet)."""
    return io.read_table(path, filters=_filters(path, subjects, trials))


def _robot_names(dataset: Path, wanted: list[str] | None) -> list[str]:
    found = sorted(p.stem for p in (dataset / "retarget").glob("*.parquet")) if (dataset / "retarget").is_dir() else []
    found += [p.stem for p in (dataset / "workspace").glob("*.parquet")] if (dataset / "workspace").is_dir() else []
    found = sorted(set(found))
    if wanted:
        unknown = [r for r in wanted if r not in found]
        if unknown:
            raise HandpipeError(f"{dataset}: expected retarget/<robot>.parquet or workspace/<robot>.parquet for "
                                f"--robot {', '.join(unknown)}, found {', '.join(found) or 'none'} "
                                "(run `handpipe fit retarget --robot NAME` first)")
        return list(wanted)
    return found


def _fit_names(dataset: Path) -> list[str]:
    base = dataset / "synergies"
    if not base.is_dir():
        return []
    # a fit is a folder holding at least one of the fit tables (synergies/comparisons/ is not a fit)
    return sorted(p.name for p in base.iterdir() if p.is_dir() and not p.name.startswith(".")
                  and any(io.table_exists(p / Path(catalog.TABLES[n].path).name) for n in _FIT_TABLES))


DEFAULT_MAX_GLOVE_FRAMES = 200_000


def load_report_tables(dataset: Path, subjects: list[str] | None, trials: list[str] | None,
                       robots: list[str] | None, unreadable: dict[str, str] | None = None,
                       max_glove_frames: int = DEFAULT_MAX_GLOVE_FRAMES, decimated: dict[str, Any] | None = None
                       ) -> tuple[dict, dict, dict, dict]:
    """(plain tables, {robot: {retarget, workspace}}, {fit: {synergies, …}}, {comparison: table}) that exist.

    The glove table is read streamed and decimated to at most ``max_glove_frames`` rows (every k-th frame;
    0: all), so a large dataset's report never holds the whole table; ``decimated`` gets
    ``{"glove": (rows in all, k)}`` when frames were left out.

    A table that exists but cannot be read (schema mismatch, damaged file) is left out of the report and
    recorded in ``unreadable`` (relative path → reason) — the report says so instead of failing."""
    import pyarrow as pa

    from handpipe.schemas import SchemaError

    unreadable = {} if unreadable is None else unreadable

    def read(p: Path, select: bool = True, max_rows: int = 0):
        try:
            if max_rows:
                d, n, k = io.read_table_decimated(p, max_rows, _filters(p, subjects, trials) if select else None)
                if k > 1 and decimated is not None:
                    decimated[str(p.relative_to(dataset))] = (n, k)
                return d
            return read_selected(p, subjects, trials) if select else io.read_table(p)
        except (HandpipeError, SchemaError, OSError, pa.ArrowException) as e:
            unreadable[str(p.relative_to(dataset))] = str(e).splitlines()[0][:300]
            return None

    tables: dict[str, pd.DataFrame] = {}
    for name in _PLAIN:
        p = dataset / catalog.TABLES[name].path
        if io.table_exists(p) and (d := read(p, max_rows=max_glove_frames if name == "glove" else 0)) is not None:
            tables[name] = d
    rob: dict[str, dict[str, pd.DataFrame]] = {}
    for r in _robot_names(dataset, robots):
        rob[r] = {}
        for name in ("retarget", "workspace"):
            p = dataset / catalog.TABLES[name].resolve(robot=r)
            if io.table_exists(p) and (d := read(p)) is not None:
                rob[r][name] = d
                if name == "retarget":
                    # robot model source, tips and the finger lengths it was scaled to
                    rob[r]["meta"] = io.table_metadata(p).get("extra", {})
    fits: dict[str, dict[str, pd.DataFrame]] = {}
    for f in _fit_names(dataset):
        fits[f] = {}
        for name in _FIT_TABLES:
            p = dataset / catalog.TABLES[name].resolve(fit=f)
            # synergy tables describe the whole fit; only per-frame ones are cut to the selection
            if io.table_exists(p) and (d := read(p, select=name == "synergy_weights")) is not None:
                fits[f][name] = d
    cmp_dir = dataset / "synergies" / "comparisons"
    comparisons = {}
    for p in sorted(cmp_dir.glob("*.parquet")) if cmp_dir.is_dir() else []:
        if (d := read(p, select=False)) is not None:
            comparisons[p.stem] = d
    return tables, rob, fits, comparisons


def robust_summary(dataset: Path) -> dict:
    """``dataset_summary`` (the ``report card`` numbers), still answering when a table file is damaged:
    such a table is listed with rows ``None`` and the reason goes to ``unreadable``."""
    import pyarrow as pa

    try:
        return dataset_summary(dataset)
    except (pa.ArrowException, OSError):
        pass
    manifest = runner.load_manifest(dataset)
    present: dict[str, Any] = {}
    missing, unreadable = [], {}
    for ref in catalog.TABLES.values():
        if "{" in ref.path:
            head, tail = ref.path.split("{")[0], ref.path.split("}")[-1]
            base = dataset / head
            cands = [Path(str(p) + tail) if tail.startswith("/") else p
                     for p in sorted(base.glob("*")) if not p.name.startswith(".")] if base.is_dir() else []
            paths = [c for c in cands if io.table_exists(c)]
        else:
            paths = [dataset / ref.path] if io.table_exists(dataset / ref.path) else []
        if not paths:
            missing.append(ref.path)
        for tp in paths:
            rel = str(tp.relative_to(dataset))
            try:
                files = [tp] if tp.is_file() else sorted(tp.rglob("*.parquet"))
                present[rel] = sum(io.parquet_file(f).metadata.num_rows for f in files)
            except (pa.ArrowException, OSError, HandpipeError) as e:
                present[rel] = None
                unreadable[rel] = unreadable_reason(tp, e, dataset)
    return {"dataset": str(dataset), "tables": present, "missing": missing, "runs": manifest["runs"],
            "unreadable": unreadable}


def _hand_loader():
    try:
        from handpipe.stages.handmodel import load_hand
    except ModuleNotFoundError:
        return None
    return load_hand


def write_rrd(path: Path, tables: dict, robots: dict, fits: dict, *, image_stride: int, image_root: Path,
              app_id: str, progress) -> Any:
    import rerun as rr

    from handpipe.stages import viz_rerun

    from .paths import image_resolver, model_file_resolver

    rec = rr.RecordingStream("handpipe", recording_id=app_id)
    with io.staged_path(path) as tmp:
        rec.save(tmp)
        res = viz_rerun.log_dataset(rec, tables, robots=robots, fits=fits, load_hand=_hand_loader(),
                                    image_stride=image_stride, image_path=image_resolver(image_root),
                                    model_file=model_file_resolver(image_root), progress=progress)
        rec.send_blueprint(viz_rerun.make_blueprint(res), make_active=True, make_default=True)
        rec.flush()
        rec.disconnect()  # closes the file sink: writes the footer the readers index by
        del rec
    return res


def write_html(out_dir: Path, summary: dict, tables: dict, robots: dict, fits: dict, comparisons: dict, progress=None) -> list:
    """Build the static report and write it atomically (module-level so a worker process can run it)."""
    from handpipe.stages import report_html

    files, sections = report_html.build_report(summary, tables, robots=robots, fits=fits, comparisons=comparisons,
                                               progress=progress or (lambda n: None))
    with io.staged_path(out_dir) as tmp:
        for rel, data in files.items():
            p = tmp / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
    return sections


def _check_output(path: Path, flag: str, directory: bool) -> None:
    """An output path the report can write: a directory (``--html``) or a file (``--save``), under directories."""
    if path.exists() and path.is_dir() != directory:
        raise HandpipeError(f"{flag} {path}: expected {'a directory' if directory else 'a file name'}, found "
                            f"{'a directory' if path.is_dir() else 'a file'} there")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise HandpipeError(f"{flag} {path}: expected {parent} to be a directory, found a file")
            break


def report_cmd(
    ctx: typer.Context,
    dataset: Optional[Path] = typer.Option(None, "--in", help="Dataset directory (required unless a sub-command such as `card` is given)."),
    save: Optional[Path] = typer.Option(None, "--save", help=f"Rerun recording to write (.rrd). Default: DATASET/{DEFAULT_RRD}."),
    spawn: bool = typer.Option(False, "--spawn", help="Also open the recording in the Rerun viewer (needs a display)."),
    html_dir: Optional[Path] = typer.Option(None, "--html", help=f"Directory for the static HTML report (index.html + figures/*.png). Default: DATASET/{DEFAULT_HTML}."),
    no_html: bool = typer.Option(False, "--no-html", help="Write only the Rerun recording."),
    robot: Optional[list[str]] = typer.Option(None, "--robot", help="Robot hand(s) to show (retarget/<NAME>.parquet); repeat for several. Default: every robot in the dataset."),
    subject: Optional[list[str]] = typer.Option(None, "--subject", help="Only these subject ids (repeatable). Default: all."),
    trial: Optional[list[str]] = typer.Option(None, "--trial", help="Only these trial ids (repeatable). Default: all."),
    jobs: int = options.number(1, "--jobs", "-j", ge=1, le=64, help="Processes: 2 renders the HTML figures in a second process while the recording is logged (faster on an idle multi-core machine); 1 does both in this process."),
    image_stride: int = options.number(1, "--image-stride", ge=1, le=10**6, help="Log every N-th RGB-D image (colour + depth) to keep big recordings small; markers and poses are logged for every frame."),
    max_glove_frames: int = options.number(DEFAULT_MAX_GLOVE_FRAMES, "--max-glove-frames", ge=0, le=10**10,
                                           help="Show at most this many glove frames (every k-th frame of a larger table, "
                                                "read streamed: memory stays bounded); 0: all. See docs/report.md."),
) -> None:
    """Rerun recording + static HTML report of a dataset (whatever tables it has; missing ones are listed).

    3D: camera with colour and back-projected depth, markers, palm frame, the human24 skeleton from the
    glove angles and the scaled robot hand(s) beside it with fingertip residuals. Time series (deg, mm)
    with annotated phases on the `frame` and `time` (s) timelines; synergy sweeps, scree, loadings,
    joint ranking, SHM errors and workspace clouds. Open the result with `rerun DATASET/report/handpipe.rrd`.
    """
    if ctx.invoked_subcommand is not None:
        return
    if dataset is None:
        raise HandpipeError("handpipe report: expected --in DATASET (or a sub-command: `handpipe report card --in DATASET`), found neither")
    t0 = time.perf_counter()
    summary = robust_summary(dataset)
    unreadable: dict[str, str] = {}
    decimated: dict[str, Any] = {}
    tables, robots, fits, comparisons = load_report_tables(dataset, subject, trial, robot, unreadable, max_glove_frames, decimated)
    for rel, (n, k) in decimated.items():
        ui.info(f"{dataset / rel}: {n} frames, every {k}-th shown ({len(tables['glove'])} frames; --max-glove-frames {max_glove_frames})")
    summary["decimated"] = {rel: {"rows": n, "every": k} for rel, (n, k) in decimated.items()}
    summary["unreadable"] = {**summary.get("unreadable", {}), **unreadable}
    for rel, why in unreadable.items():
        ui.warn(f"{dataset / rel}: left out of the report: {why}")
    if (subject or trial) and not any(len(d) for n, d in tables.items() if n in ("glove", "frames")):
        sel = ", ".join([f"subject {s}" for s in subject or []] + [f"trial {t}" for t in trial or []])
        raise HandpipeError(f"{dataset}: expected frames of {sel}, found none in the glove/frames tables")
    rrd = save or dataset / DEFAULT_RRD
    if rrd.suffix != ".rrd":
        raise HandpipeError(f"--save {rrd}: expected a file name ending in .rrd, found {rrd.suffix or 'no suffix'}")
    out_dir = html_dir or dataset / DEFAULT_HTML
    # both outputs checked before anything is written: a report never ends half-written on a bad path
    _check_output(rrd, "--save", directory=False)
    if not no_html:
        _check_output(out_dir, "--html", directory=True)
    with ui.progress("report", total=3 + (0 if no_html else 2)) as bar:
        sections = None
        pool = fut = None
        if not no_html and jobs > 1:
            # the figures render in a second process while this one logs the recording (both CPU-bound);
            # 'spawn' because forking a process that holds Arrow/Rerun threads is not safe
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            pool = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"))
            fut = pool.submit(write_html, out_dir, summary, tables, robots, fits, comparisons, None)
        try:
            res = write_rrd(rrd, tables, robots, fits, image_stride=image_stride, image_root=dataset,
                            app_id=f"handpipe-{dataset.resolve().name}", progress=bar.advance)
            if fut is not None:
                sections = fut.result()
                bar.advance(2)
            elif not no_html:
                sections = write_html(out_dir, summary, tables, robots, fits, comparisons, bar.advance)
        finally:
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
    for n in res.notes:
        ui.detail(n)
    for w in res.warnings:
        ui.warn(w)
    if summary["missing"]:
        ui.info("missing tables (not in the report): " + ", ".join(summary["missing"]))
    ui.info(f"recording: {len(res.entities)} entities, {res.n_frames} frames ({time.perf_counter() - t0:.1f} s)")
    ui.out.print(f"open the recording:  rerun {rrd}", soft_wrap=True)
    if sections is not None:
        ui.out.print(f"open the report:     {(out_dir / 'index.html').resolve()}", soft_wrap=True)
    if spawn:
        # the viewer reads the finished file; detached so the command returns
        subprocess.Popen([sys.executable, "-m", "rerun", str(rrd)], start_new_session=True,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
