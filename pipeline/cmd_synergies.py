"""``handpipe fit synergies``, ``handpipe fit shm`` (incl. ``--apply``) and ``handpipe fit compare-synergies``.

Input: a dataset (``--in DATASET --table glove|glove_sensors|retarget/NAME``) or a Parquet/CSV
table given directly (``--in FILE --joints a,b,…``).  Tables are streamed file by file and
batch by batch (``io.scan_batches``), in a fixed order, so frame-level fits of any length run in
bounded memory and reruns give identical files.  The fits themselves are stages
(``stages.synergy_tables``, ``stages.shm.fit_shm_tables``) fed with those batches.

Output: into a dataset, through the stage runner (``DATASET/synergies/<fit>/…``, manifest,
skip-if-unchanged).  With ``--out DIR`` (or a direct table as input, default
``<table folder>/synergies/<fit>/``) the runner writes the tables straight into DIR
(``runner.write_outputs``: all staged first, then renamed into place); there is no manifest there.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Optional

import typer

from handpipe.schemas import HUMAN24_JOINTS, load_table_schema, schema_from_arrow

from . import catalog, io, options, runner, ui
from .errors import HandpipeError
from .paths import NAME_FORM, check_name, check_out_file, is_path_component

if TYPE_CHECKING:  # for annotations only: the modules are imported inside the functions that use them
    import numpy as np
    import pandas as pd

    from handpipe.stages.batches import Batch

BATCH_ROWS = 1 << 17  # rows per batch: bounds memory (~30 MB of float64 per batch for 24 joints)


# =========================================================================== input tables
@dataclass
class Source:
    path: Path                      # the table: .parquet file, table directory or .csv
    dataset: Optional[Path]         # dataset root when the table is a catalog table
    table: Optional[str]            # catalog table name (glove, glove_sensors, retarget)
    robot: Optional[str] = None
    columns: list[str] = field(default_factory=list)
    n_rows: int = 0
    files: list[Path] = field(default_factory=list)  # the table's Parquet files, in reading order
    schema_joints: Optional[list[str]] = None
    schema_name: Optional[str] = None
    shown: Optional[Path] = None    # how messages name the table: DATASET/glove, not the pinned snapshot it is read from

    @property
    def label(self) -> str:
        return str(self.shown or self.path)


def _is_dataset(p: Path) -> bool:
    return p.is_dir() and ((p / runner.MANIFEST).exists() or any(
        io.table_exists(p / catalog.TABLES[t].path) for t in ("glove", "glove_sensors")) or (p / "retarget").is_dir())


def resolve_source(inp: Path, table: Optional[str], write: bool = False) -> Source:
    """The table to fit.  ``write``: the fit is written into the dataset, whose writer lock is then taken before its
    table is resolved and read (the fit pairs with the snapshot it commits on top of, docs/datasets.md)."""
    inp = Path(inp)
    if not inp.exists():
        raise HandpipeError(f"{inp}: expected a dataset directory or a Parquet/CSV table, found nothing there")
    if table is not None or _is_dataset(inp):
        table = table or "glove"
        robot = None
        if table in ("glove", "glove_sensors", "hand_model"):
            rel = catalog.TABLES[table].path
        elif table.startswith("retarget/"):
            robot = table.split("/", 1)[1].removesuffix(".parquet")
            if not is_path_component(robot):
                raise HandpipeError(f"--table: expected retarget/NAME with NAME a robot of the dataset's retarget/ folder "
                                    f"(no '/', not starting with '.'), found {table!r}")
            rel = catalog.TABLES["retarget"].resolve(robot=robot)
        else:
            raise HandpipeError(f"--table: expected glove, glove_sensors, hand_model or retarget/NAME, found {table!r}")
        if write and inp.is_dir():
            runner.hold_writer_lock(inp, log=ui.info)
        path = io.pinned_path(inp / rel)   # the version of the snapshot this command reads (docs/datasets.md)
        if not io.table_exists(path):
            raise HandpipeError(f"{inp / rel}: table {table!r} not found in dataset {inp} (run the stage that writes it first)")
        src = Source(path, inp, table.split("/")[0], robot, shown=inp / rel)
    else:
        src = Source(inp, None, None)
    _inspect(src)
    return src


def _inspect(src: Source) -> None:
    import pandas as pd
    import pyarrow.parquet as pq

    p = src.path
    if p.is_file() and p.suffix.lower() == ".csv":
        head = pd.read_csv(p, nrows=0)
        src.columns = list(head.columns)
        with open(p, "rb") as f:
            src.n_rows = max(sum(1 for _ in f) - 1, 0)
        return
    files = io.table_files(p)
    if not files:
        if p.is_dir() and src.dataset is None:   # a folder that is neither a dataset nor a table
            raise HandpipeError(f"{p}: expected a dataset (a folder with a glove/ or glove_sensors/ table, or a manifest.json) "
                                f"or a Parquet/CSV table, found a folder without any (run handpipe ingest glove --out {p} first)")
        raise HandpipeError(f"{src.label}: expected Parquet files (or a .csv), found none")
    src.files = files
    try:
        sch = pq.read_schema(files[0])
    except Exception as e:  # noqa: BLE001 — pyarrow raises several types for corrupt files
        raise HandpipeError(f"{_shown_file(src, files[0])}: expected a Parquet file, found unreadable data ({e})") from e
    src.columns = list(sch.names) + [k for k in io.partition_keys(p, files) if k not in sch.names]
    src.n_rows = sum(pq.ParquetFile(f).metadata.num_rows for f in files)
    ts = schema_from_arrow(sch)
    if ts is not None:
        src.schema_name = ts.name
        src.schema_joints = ts.extra.get("joints")


def _shown_file(src: Source, f: Path) -> Path:
    """A file of the table as messages name it: under DATASET/<table>, not under the pinned snapshot."""
    try:
        return (src.shown or src.path) / Path(f).relative_to(src.path)
    except ValueError:
        return Path(f)


def parse_filters(phase: Optional[str], where: Optional[list[str]]) -> Optional[dict[str, list[str]]]:
    """--phase a,b and --where COL=V1,V2 (repeatable) -> {column: allowed values}."""
    out: dict[str, list[str]] = {}
    if phase:
        out["phase"] = _csv_list(phase) or []
    for w in where or []:
        if "=" not in w or not w.split("=", 1)[0].strip():
            raise HandpipeError(f"--where: expected COLUMN=V1,V2, found {w!r}")
        col, vals = w.split("=", 1)
        out.setdefault(col.strip(), [])
        out[col.strip()] += _csv_list(vals) or []
    return out or None


def _csv_list(s: Optional[str]) -> Optional[list[str]]:
    if s is None:
        return None
    out = [x.strip() for x in s.split(",") if x.strip()]
    return out or None


def choose_joints(src: Source, joints: Optional[str]) -> list[str]:
    want = _csv_list(joints)
    if want is None:
        if src.table == "glove" or set(HUMAN24_JOINTS) <= set(src.columns):
            want = list(HUMAN24_JOINTS)
        elif src.table == "retarget" and src.robot:
            hand = _robot_hand(src)
            want = list(hand.joint_names) if hand is not None else (_extra(src).get("joints") or None)
        elif src.table == "glove_sensors":
            fixed = set(load_table_schema("glove_sensors").column_names)
            want = [c for c in src.columns if c not in fixed]
        elif src.schema_joints:
            want = list(src.schema_joints)
        if not want:
            raise HandpipeError(f"{src.label}: expected --joints naming the joint-angle columns, found no default for this table "
                                f"(columns: {', '.join(src.columns[:30])})")
    missing = [j for j in want if j not in src.columns]
    if missing:
        raise HandpipeError(f"{src.label}: expected joint column(s) {', '.join(missing)}, found columns {', '.join(src.columns[:40])}")
    if len(set(want)) != len(want):
        raise HandpipeError(f"--joints: expected distinct names, found duplicates in {want}")
    if len(want) < 2:
        raise HandpipeError(f"--joints: expected at least 2 joints, found {want}")
    return want


def iter_batches(src: Source, joints: list[str], others: list[str]) -> Iterator[tuple[np.ndarray, pd.DataFrame]]:
    """The table in a fixed order, in batches of at most BATCH_ROWS rows: (joint matrix float64, other columns).

    Joint columns go from Arrow straight into one float64 matrix (nulls become NaN); only the
    id columns that are asked for are converted to pandas."""
    import numpy as np
    import pandas as pd
    import pyarrow as pa

    if src.path.suffix.lower() == ".csv":
        for df in pd.read_csv(src.path, usecols=[c for c in joints + others if c in src.columns], chunksize=BATCH_ROWS):
            yield _numeric(df[joints], src, joints), df[[c for c in others if c in df.columns]]
        return
    for b in io.scan_batches(src.path, list(dict.fromkeys(joints + others)), BATCH_ROWS, src.files):
        X = np.empty((b.num_rows, len(joints)))
        for i, j in enumerate(joints):
            if j not in b.schema.names:
                raise HandpipeError(f"{src.label}: expected joint column {j!r} in every file of the table, found a file without it")
            col = b.column(j)
            if not (pa.types.is_floating(col.type) or pa.types.is_integer(col.type) or pa.types.is_decimal(col.type)):
                raise HandpipeError(f"{src.label}: expected a numeric joint column {j!r} (rad), found type {col.type}")
            X[:, i] = col.to_numpy(zero_copy_only=False)
        have = [c for c in others if c in b.schema.names]
        ids = b.select(have).to_pandas() if have else pd.DataFrame(index=pd.RangeIndex(b.num_rows))
        yield X, ids


def _numeric(df: pd.DataFrame, src: Source, joints: list[str]) -> np.ndarray:
    import numpy as np

    try:
        return df.to_numpy(dtype=np.float64)
    except (ValueError, TypeError) as e:
        raise HandpipeError(f"{src.label}: expected numeric joint columns {joints}, found non-numeric values ({e})") from e


def iter_rows(src: Source, joints: list[str], id_cols: list[str], filters: Optional[dict[str, list[str]]], counter: dict) -> Iterator[Batch]:
    """Joint matrix + id columns per batch (``stages.batches.select_rows``: rows failing ``filters``, from
    --phase / --where, or with non-finite joints are left out and counted)."""
    from handpipe.stages.batches import select_rows

    missing = [c for c in (filters or {}) if c not in src.columns]
    if missing:
        raise HandpipeError(f"{src.label}: expected column(s) {', '.join(missing)} to filter on (--phase/--where), "
                            f"found columns {', '.join(src.columns[:30])}")
    others = [c for c in dict.fromkeys(id_cols + list(filters or {})) if c not in joints]
    return select_rows(iter_batches(src, joints, others), id_cols, filters, counter, joints=joints, label=src.label)


# =========================================================================== hands, limits
def _load_hand(name: Optional[str]):
    if not name:
        return None
    try:
        from handpipe.stages.handmodel import load_hand
    except ModuleNotFoundError:
        ui.warn("handpipe.stages.handmodel is not available: no joint limits or fingertip errors")
        return None
    return load_hand(name)


def _extra(src: Source) -> dict:
    try:
        return io.table_metadata(src.path).get("extra", {}) or {}
    except Exception:  # noqa: BLE001 — metadata is optional
        return {}


def _robot_hand(src: Source):
    """The robot of retarget/NAME: a shipped model by name, else the URDF/model file the retargeting recorded."""
    try:
        return _load_hand(src.robot)
    except HandpipeError:
        meta = _extra(src)
        source = meta.get("robot_source")
        if source and Path(str(source)).exists():
            try:
                return _load_hand_from(source, meta.get("tips"))
            except HandpipeError as e2:
                e = e2
        ui.warn(f"{e}; no joint limits or fingertip errors for {src.robot}")
        return None


def _load_hand_from(source: str, tips):
    from handpipe.stages.handmodel import load_hand
    return load_hand(source, tips=tips) if tips else load_hand(source)


def hand_for(src: Source, joints: list[str], hand: Optional[str], by_names: bool = False):
    """The table's hand model: --hand, the robot of retarget/NAME, human24 for glove (and, with ``by_names``,
    for any table whose joints are all human24 names)."""
    if hand:
        return _load_hand(hand)
    if src.table == "retarget" and src.robot:
        return _robot_hand(src)
    if src.table in ("glove", "hand_model") or (by_names and src.table is None and set(joints) <= set(HUMAN24_JOINTS)):
        return _load_hand("human24")
    return None


def limits_for(joints: list[str], hand, limits_file: Optional[Path]) -> tuple[Optional[np.ndarray], Optional[np.ndarray], str]:
    """(lower, upper) in rad per joint, -inf/inf where unknown; None when nothing is known."""
    import numpy as np

    lo = np.full(len(joints), -np.inf)
    hi = np.full(len(joints), np.inf)
    what = "none"
    if hand is not None:
        names = list(hand.joint_names)
        for i, j in enumerate(joints):
            if j in names:
                lo[i], hi[i] = hand.lower[names.index(j)], hand.upper[names.index(j)]
        what = f"hand model {hand.name}"
    if limits_file is not None:
        from handpipe.stages.handmodel_files import read_joint_limits

        lim = read_joint_limits(limits_file)
        for i, j in enumerate(joints):
            if j in lim:
                lo[i], hi[i] = lim[j]
        what = str(limits_file)
    if not (np.isfinite(lo).any() or np.isfinite(hi).any()):
        return None, None, "none"
    return lo, hi, what


# =========================================================================== writing
def _default_name(src: Source) -> str:
    if src.table == "retarget":
        return f"retarget-{src.robot}"
    if src.table:
        return src.table
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", src.path.stem if src.path.is_file() else src.path.name)


def fit_name(name: Optional[str], src: Source) -> str:
    """The fit's folder name, synergies/NAME/: --name (checked: one safe path component) or the default."""
    if name is not None:
        return check_name(name, "--name")
    fit = _default_name(src)
    if not is_path_component(fit):   # e.g. a folder named '..' or '.hidden' given as --in
        raise HandpipeError(f"--name: expected a fit name for synergies/NAME/, found the default {fit!r} (from --in); "
                            f"pass --name with {NAME_FORM}")
    return fit


def emit(stage: str, src: Source, out: Optional[Path], name: str, params: dict, compute: Callable[[], runner.StageOutput],
         force: bool) -> tuple[dict[str, Path], dict[str, Any]]:
    """Write the stage's tables into the dataset (runner) or into ``out`` (atomic per file)."""
    if out is None and src.dataset is not None:
        pv = {"fit": name}
        if src.robot:
            pv["robot"] = src.robot
        res = runner.run_stage(stage, src.dataset, params, [], compute, force=force, input_tables=[src.table],
                               path_vars=pv, key=name, log=ui.info)
        return res.outputs, res.summary
    if out is None:
        base = src.path.parent if src.path.is_file() else src.path.parent
        out = base / "synergies" / name
    result = compute()
    written = runner.write_outputs(Path(out), result, stage, log=ui.info)
    return written, result.summary


# =========================================================================== the fits
def _rows(src: Source, joints: list[str], filters: Optional[dict[str, list[str]]]):
    """``rows(id_cols, counter)`` for the stages: fresh selected batches of the table at each call."""
    def rows(id_cols: list[str], counter: dict):
        return iter_rows(src, joints, id_cols, filters, counter)
    return rows


def synergy_tables(src: Source, joints: list[str], group_by: Optional[list[str]], filters: Optional[dict[str, list[str]]],
                   n_components: int, standardize: bool, lower, upper, open_posture: str,
                   t_open: float, t_close: float, rate: float, weights: bool,
                   weights_rel: str = "synergy_weights.parquet") -> runner.StageOutput:
    """The synergy fit (``stages.synergy_tables``); frame-level weights stream into a compressed in-memory
    Parquet file, so memory stays at the compressed size (~40 MB per million frames), not a DataFrame of every frame."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from handpipe.stages.synergy_tables import fit_synergy_tables

    wschema = load_table_schema("synergy_weights")
    sink, state = pa.BufferOutputStream(), {"writer": None, "rows": 0}

    def weights_sink(df: pd.DataFrame) -> None:
        tbl = io.to_arrow(df, wschema, {"n_components": int(sum(c.startswith("alpha_") for c in df.columns))})
        if state["writer"] is None:
            state["writer"] = pq.ParquetWriter(sink, tbl.schema, compression="zstd")
        state["writer"].write_table(tbl)
        state["rows"] += tbl.num_rows

    fit = fit_synergy_tables(_rows(src, joints, filters), joints, columns=src.columns, n_rows=src.n_rows, label=src.label,
                             group_by=group_by, filters=filters, n_components=n_components, standardize=standardize,
                             lower=lower, upper=upper, open_posture=open_posture, t_open=t_open, t_close=t_close,
                             rate=rate, weights=weights, weights_sink=weights_sink, progress=ui.progress)
    files = {}
    if state["writer"] is not None:  # already a Parquet file with the synergy_weights schema
        state["writer"].close()
        files[weights_rel] = sink.getvalue()  # a pyarrow Buffer: written out through the buffer protocol, no bytes copy
        fit.summary["synergy_weights_rows"] = state["rows"]
    return runner.StageOutput(tables=fit.tables, files=files, summary=fit.summary, metadata=fit.metadata)


def shm_tables(src: Source, joints: list[str], filters, hand, family_col: Optional[str], rank_components: int,
               variance_threshold: Optional[float], rank_method: str, selection: str, cv: str, fingertip_frames: int):
    from handpipe.stages.shm import fit_shm_tables

    fit = fit_shm_tables(_rows(src, joints, filters), joints, columns=src.columns, n_rows=src.n_rows, label=src.label,
                         hand=hand, family_column=family_col, rank_components=rank_components,
                         variance_threshold=variance_threshold, rank_method=rank_method, selection=selection, cv=cv,
                         fingertip_frames=fingertip_frames, progress=ui.progress)
    return runner.StageOutput(tables=fit.tables, metadata=fit.metadata, summary=fit.summary)


# =========================================================================== commands
_IN_HELP = "Dataset directory (with --table) or a Parquet/CSV table of joint angles (then --joints names the columns)."
_TABLE_HELP = "Table of the dataset: glove (human24 joints, rad), glove_sensors (calibrated sensor angles, rad), hand_model (human24 joints fitted to keypoints, rad) or retarget/NAME (robot joints). Default: glove."
_WHERE_HELP = ("Keep only rows where COLUMN is one of the values, as COLUMN=V1,V2 (repeatable; compared as text), "
               "e.g. --where subject=S01,S02 or --where grasp=circular_power — to fit subject groups or grasp families apart.")
_JOINTS_HELP = "Comma-separated joint columns (rad). Default: the human24 joints for glove, the sensor columns for glove_sensors, the robot's joints for retarget/NAME."


def synergies_cmd(
    inp: Path = typer.Option(..., "--in", help=_IN_HELP),
    table: Optional[str] = typer.Option(None, "--table", help=_TABLE_HELP),
    joints: Optional[str] = typer.Option(None, "--joints", help=_JOINTS_HELP),
    group_by: Optional[str] = typer.Option(None, "--group-by", help="Comma-separated columns: one row of C per group (the mean over subjects of each subject's mean, DEXMART style). Default: one row per frame."),
    phase: Optional[str] = typer.Option(None, "--phase", help="Use only frames whose phase is one of these (comma-separated, e.g. hold). Default: all frames."),
    where: Optional[list[str]] = typer.Option(None, "--where", help=_WHERE_HELP),
    components: int = options.number(3, "--components", "-k", ge=1, le=1000, help="Synergies K kept for weights, ranges and trajectories (synergies.parquet lists all)."),
    standardize: bool = typer.Option(False, "--standardize/--covariance", help="PCA on the correlation matrix (joints scaled by their std) instead of the covariance."),
    limits: Optional[Path] = typer.Option(None, "--limits", help="Joint limits file, rad: JSON mapping each joint to a list (lower, upper), or CSV with columns joint,lower,upper. Default: the table's hand model (human24 for glove, the robot for retarget/NAME); none for glove_sensors and direct tables."),
    hand: Optional[str] = typer.Option(None, "--hand", help="Hand model for the joint limits (name or path). Default: from the table."),
    open_posture: str = typer.Option("zeros", "--open", help="Open-hand posture of the reach-to-grasp: 'zeros' (all joints 0 rad, clipped to the limits) or a grasp label / group value of C."),
    t_open: float = options.number(3.0, "--t-open", gt=0, le=3600, help="Seconds from the zero offset to the open hand."),
    t_close: float = options.number(3.0, "--t-close", gt=0, le=3600, help="Seconds from the open hand to the grasp."),
    rate: float = options.number(10.0, "--rate", gt=0, le=1e4, help="Samples per second of the trajectories (Hz); rate x (t-open + t-close) is at most 100,000 samples per trajectory."),
    weights: bool = typer.Option(True, "--weights/--no-weights", help="Write the weights of every row of C (frame-level fits stream them into a compressed file; --no-weights skips them)."),
    name: Optional[str] = typer.Option(None, "--name", help="Fit name: outputs go to DATASET/synergies/NAME/. Default: the table name (glove, glove_sensors, retarget-NAME) or the file stem."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write the tables into this folder instead (no manifest). Default for direct tables: <table folder>/synergies/NAME/."),
    force: bool = typer.Option(False, "--force", help="Re-run even if inputs and parameters are unchanged."),
    wait: Optional[float] = options.wait(),
) -> None:
    """Postural synergies (PCA) of a joint-angle table: synergies, synergy_weights, synergy_ranges, synergy_trajectories (Parquet, rad)."""
    from handpipe.stages.synergies import check_trajectory_size

    check_trajectory_size(t_open, t_close, rate)   # before the table is read: a one-line error, not a 64 GB allocation
    src = resolve_source(inp, table, write=out is None)
    js = choose_joints(src, joints)
    gb = _csv_list(group_by)
    ph = parse_filters(phase, where)
    h = hand_for(src, js, hand)
    lo, hi, lim_src = limits_for(js, h, limits)
    fit = fit_name(name, src)
    params = {"joints": js, "group_by": gb, "filters": ph, "components": components, "standardize": standardize,
              "limits": lim_src, "open": open_posture, "t_open": t_open, "t_close": t_close, "rate": rate,
              "weights": weights, "source": str(src.path) if src.dataset is None else src.table}
    if src.dataset is None or out is not None:
        params["input_rows"] = src.n_rows
    outputs, summary = emit("fit.synergies", src, out, fit, params,
                            lambda: synergy_tables(src, js, gb, ph, components, standardize, lo, hi, open_posture,
                                                   t_open, t_close, rate, weights,
                                                   catalog.TABLES["synergy_weights"].resolve(fit=fit)), force)
    evr = summary.get("explained_variance_ratio", [])
    ui.out.print(f"synergies {fit}: {len(js)} joints, {summary.get('rows_of_C', '?')} rows of C; variance explained by the first "
                 f"{len(evr)}: " + ", ".join(f"{100 * v:.1f}%" for v in evr) + f" (cumulative {100 * sum(evr):.1f}%)")
    if summary.get("nonfinite_rows_skipped"):
        ui.warn(f"{summary['nonfinite_rows_skipped']} rows with NaN/inf joint angles were left out")
    _warnings(summary)
    ui.out.print(f"outputs: {Path(outputs['synergies']).parent}")


def _warnings(summary: dict) -> None:
    """The fit's own warnings (rank-deficient data ...), with the stage parameters shown as flags."""
    from .errors import cli_message

    for w in summary.get("warnings") or []:
        ui.warn(cli_message(HandpipeError(w, param=("n_components", "rank_components"))))


def shm_cmd(
    inp: Path = typer.Option(..., "--in", help=_IN_HELP),
    table: Optional[str] = typer.Option(None, "--table", help=_TABLE_HELP),
    joints: Optional[str] = typer.Option(None, "--joints", help=_JOINTS_HELP),
    phase: Optional[str] = typer.Option(None, "--phase", help="Use only frames whose phase is one of these (comma-separated). Default: all frames."),
    where: Optional[list[str]] = typer.Option(None, "--where", help=_WHERE_HELP),
    family_column: Optional[str] = typer.Option(None, "--family-column", help="Column with the grasp family / label: errors are also reported per value (a column the table must have). Default: grasp, when the table has it."),
    rank_components: int = options.number(5, "--rank-components", ge=1, le=1000, help="Principal components m used for the joint ranking (the paper: 5)."),
    variance_threshold: Optional[float] = options.number(None, "--variance-threshold", gt=0, le=1, help="Instead of --rank-components: the smallest m whose cumulative explained variance reaches this fraction (e.g. 0.88)."),
    rank_method: str = typer.Option("cobos", "--rank-method", help="Ranking that orders the joints of the k1..kN models: cobos (weighted standardised loadings), communality or loading."),
    selection: str = typer.Option("greedy", "--selection", help="How the k1..kN models pick their independent joints after the mandatory ones: greedy (forward selection, least reconstruction error) or ranking (the order of the joint ranking, --rank-method)."),
    cv: str = typer.Option("auto", "--cv", help="Cross-validation: auto (leave one subject out if >= 2 subjects, else one trial, else 5 contiguous blocks), subject, trial, block or none."),
    fingertip_frames: int = options.number(5000, "--fingertip-frames", ge=0, le=10**9, help="Evenly spaced frames on which fingertip errors are computed by FK (0: none)."),
    hand: Optional[str] = typer.Option(None, "--hand", help="Hand model for fingertip errors (name or path). Default: human24 for human24 joints, the robot for retarget/NAME."),
    apply: Optional[str] = typer.Option(None, "--apply", help="Instead of fitting: reconstruct every joint of --in from the independent joints of this model (e.g. SHM9, k6, rules12) and write it to --out."),
    constraints: Optional[Path] = typer.Option(None, "--constraints", help="With --apply: the shm_constraints.parquet to use. Default: DATASET/synergies/NAME/shm_constraints.parquet."),
    name: Optional[str] = typer.Option(None, "--name", help="Fit name: outputs go to DATASET/synergies/NAME/. Default: the table name or the file stem."),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for the tables (fit) or the output table file/folder (--apply). Default for direct tables: <table folder>/synergies/NAME/."),
    force: bool = typer.Option(False, "--force", help="Re-run even if inputs and parameters are unchanged."),
    wait: Optional[float] = options.wait(),
) -> None:
    """Joint ranking and simplified hand models (1..N DoF, Cobos Table III presets, fixed rules) with cross-validated errors; or --apply one."""
    import numpy as np
    import pandas as pd

    src = resolve_source(inp, table, write=out is None and not apply)
    fit = fit_name(name, src)
    if apply:
        return _apply(src, apply, constraints, fit, out)
    from handpipe.stages.shm import check_shm_options

    js = choose_joints(src, joints)
    fam = family_column or ("grasp" if "grasp" in src.columns else None)
    # before the hand model is loaded and any row read
    check_shm_options(js, src.columns, src.label, family_column=fam, rank_components=rank_components,
                      variance_threshold=variance_threshold, rank_method=rank_method, selection=selection, cv=cv)
    h = hand_for(src, js, hand, by_names=True)
    flt = parse_filters(phase, where)
    params = {"joints": js, "filters": flt, "family_column": fam, "rank_components": rank_components,
              "variance_threshold": variance_threshold, "rank_method": rank_method, "selection": selection, "cv": cv,
              "fingertip_frames": fingertip_frames, "hand": getattr(h, "name", None),
              "source": str(src.path) if src.dataset is None else src.table}
    outputs, summary = emit("fit.shm", src, out, fit, params,
                            lambda: shm_tables(src, js, flt, h, fam, rank_components, variance_threshold,
                                               rank_method, selection, cv, fingertip_frames), force)
    shm = io.read_table(outputs["shm"])
    top = io.read_table(outputs["joint_ranking"])
    top = top[top["method"] == rank_method].sort_values("rank")["joint"].head(10).tolist()
    ui.out.print(f"shm {fit}: most important joints ({rank_method}): {', '.join(top)}")
    ui.out.print(f"cross-validation: {shm['cv'].iloc[0]}")
    allrows = shm[shm["scope"] == "all"]
    show = allrows[allrows["model"].isin(["k1", "k3", "k6", "k9", "SHM9", "SHM14", "rules12", f"k{len(js)}"])]
    for _, r in show.iterrows():
        tip = "" if pd.isna(r["rms_fingertip_error"]) else f", fingertip RMS {1000 * r['rms_fingertip_error']:.1f} mm"
        ui.out.print(f"  {r['model']:<8} {int(r['k']):>2} DoF: joint RMS {np.degrees(r['rms_joint_error']):.2f} deg, "
                     f"max {np.degrees(r['max_joint_error']):.1f} deg{tip}")
    _warnings(summary)
    ui.out.print(f"outputs: {Path(outputs['shm']).parent}")


def _apply(src: Source, model: str, constraints: Optional[Path], fit: str, out: Optional[Path]) -> None:
    import pandas as pd
    import pyarrow.parquet as pq

    from handpipe.stages.shm import apply_model

    if constraints is None:
        if src.dataset is None:
            raise HandpipeError("--apply: expected --constraints PATH/shm_constraints.parquet (the input is not a dataset)")
        constraints = src.dataset / catalog.TABLES["shm_constraints"].resolve(fit=fit)
    if out is None:
        raise HandpipeError("--apply: expected --out FILE.parquet (or a folder) for the reconstructed table")
    cons = io.read_table(constraints, "shm_constraints")
    if src.path.suffix.lower() == ".csv":
        df = pd.read_csv(src.path)
        schema = None
    else:
        df = io.read_table(src.path)
        sch = schema_from_arrow(pq.read_schema(src.files[0]))
        schema = sch
    rec, dep = apply_model(cons, model, df, source=src.label)
    if "estimated" in rec.columns:
        prev = rec["estimated"].fillna("").astype(str)
        rec["estimated"] = [",".join(dict.fromkeys([x for x in p.split(",") if x] + dep)) for p in prev]
    if schema is not None:
        n = io.write_table(out, rec, schema, {"shm_model": model, "constraints": str(constraints), "dependent": dep})
    else:
        out = Path(out)
        with io.staged_path(out) as tmp:
            (rec.to_csv(tmp, index=False) if out.suffix.lower() == ".csv" else rec.to_parquet(tmp, index=False))
        n = len(rec)
    ui.out.print(f"applied {model}: {len(dep)} dependent joints recomputed from {len(cons[(cons['model'] == model) & (cons['kind'] == 'independent')])} "
                 f"independent ones; wrote {out} ({n} rows)")


def _is_comparison(p: Path) -> bool:
    """An existing --out file compare-synergies may replace: a synergy_comparison table (its own earlier output)."""
    if not p.is_file():
        return False
    try:
        return (io.table_metadata(p).get("schema") or {}).get("name") == "synergy_comparison"
    except Exception:  # noqa: BLE001 — not a Parquet file (or unreadable): not ours
        return False


def compare_cmd(
    a: Path = typer.Argument(..., help="Fit A: a synergies.parquet or its folder (DATASET/synergies/NAME)."),
    b: Path = typer.Argument(..., help="Fit B: a synergies.parquet or its folder."),
    components: Optional[int] = options.number(None, "--components", "-k", ge=1, le=1000, integer=True, help="K: compare the first K synergies. Default: the smaller number kept by the two fits."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output file FILE.parquet (a new file, or an earlier comparison it replaces; never a folder). Default: DATASET/synergies/comparisons/A__B.parquet when both fits are in one dataset."),
    retarget_onto: Optional[str] = typer.Option(None, "--retarget-onto", help="A is a human24 fit and B a fit of this robot's joints (hand name or path): A's synergy postures are retargeted onto the robot (scaled to human24 finger lengths, open hands matched, fingertip IK) and their synergies compared with B's."),
    steps: int = options.number(9, "--steps", ge=2, le=1000, help="With --retarget-onto: postures per synergy, evenly spaced over its range (alpha_min/max_limits, else ±2 sd)."),
    align_fingers: bool = typer.Option(False, "--align-fingers/--align-hand", help="With --retarget-onto: match the open hands finger by finger instead of one rigid transform for the hand (see fit retarget --align-fingers)."),
    force: bool = typer.Option(False, "--force", help="Re-run even if inputs and parameters are unchanged."),
    wait: Optional[float] = options.wait(),
) -> None:
    """Principal angles between the first K synergies of two fits over the same joints (synergy_comparison table, rad)."""
    import numpy as np

    from handpipe.stages.compare import compare_loadings, map_postures, synergy_postures
    from handpipe.stages.synergies import Synergies

    pa_, pb_ = (p / "synergies.parquet" if p.is_dir() else p for p in (a, b))
    ds_a = pa_.parent.parent.parent
    same_ds = pa_.parent.parent.name == "synergies" and pb_.parent.parent.resolve() == pa_.parent.parent.resolve()
    if out is None and same_ds and ds_a.is_dir():
        runner.hold_writer_lock(ds_a, log=ui.info)   # the fits are read holding the lock (docs/datasets.md)
    fits = []
    for p in (pa_, pb_):
        if not p.exists():
            raise HandpipeError(f"{p}: expected a synergies.parquet (from handpipe fit synergies), found nothing there")
        fits.append(Synergies.from_frame(io.read_table(p, "synergies")))
    A, B = fits
    K = components or min(A.n_components_, B.n_components_)
    la, lb = pa_.parent.name, pb_.parent.name
    path = None
    if out is not None or not same_ds:   # the output file, checked before anything is computed (and nothing else replaced)
        if out is None:
            raise HandpipeError("compare-synergies: expected --out FILE.parquet (the two fits are not in the same dataset)")
        path = check_out_file(out, "--out", suffixes=(".parquet",), example=f"{la}__{lb}.parquet", may_replace=_is_comparison,
                              exists=f"--out {out}: a file that is not a synergy_comparison table exists there; expected a new "
                                     ".parquet path or an earlier output of compare-synergies to replace (nothing was written)")
    extra: dict[str, Any] = {}
    if retarget_onto:
        human, robot = _load_hand("human24"), _load_hand(retarget_onto)
        if human is None or robot is None:
            raise HandpipeError("--retarget-onto: expected the hand models (handpipe.stages.handmodel), found none")
        from handpipe.stages.compare import check_same_joints
        from handpipe.stages.urdf_hand import require_tip_links

        require_tip_links(robot)
        # B must be a fit of the robot's joints: checked before the (slow) retargeting of A's postures
        check_same_joints(robot.joint_names, f"--retarget-onto {retarget_onto}", B.joint_names_, str(pb_))
        rng_path = pa_.parent / "synergy_ranges.parquet"
        ranges = io.read_table(rng_path) if rng_path.exists() else None
        lo, hi, _ = limits_for(A.joint_names_, human, None)
        P = synergy_postures(A, steps, ranges, lo, hi, n_components=min(max(K, A.n_components_), len(A.joint_names_)))
        Q, resid, fingers = map_postures(P, A.joint_names_, human, robot, per_finger=align_fingers)
        from handpipe.stages.retarget import chirality

        hand_side = chirality(human, robot, fingers)   # as map_postures' frame map decided it (fit retarget's note)
        if hand_side.mirrored:
            ui.warn(hand_side.note(robot.name))
        A = Synergies(n_components=K).fit(Q, list(robot.joint_names))
        la = f"{la}@{robot.name}"
        extra = {"postures": len(P), "fingers": fingers, "aligned_per_finger": bool(align_fingers),
                 "mirrored": bool(hand_side.mirrored),
                 "median_fingertip_residual_m": float(np.median(resid)),
                 "max_fingertip_residual_m": float(np.max(resid))}
        ui.info(f"retargeted {len(P)} synergy postures of {pa_.parent.name} onto {robot.name} ({', '.join(fingers)}): "
                f"fingertip residual median {1000 * np.median(resid):.1f} mm, max {1000 * np.max(resid):.1f} mm")

    def compute():
        t = compare_loadings(A.components_.T, A.joint_names_, B.components_.T, B.joint_names_, K,
                             str(pa_) + (f" retargeted onto {retarget_onto}" if retarget_onto else ""), str(pb_))
        return runner.StageOutput(tables={"synergy_comparison": t}, metadata={"synergy_comparison": extra},
                                  summary={"similarity": float(t["subspace_similarity"].iloc[0]), **extra})

    if path is None:   # (out is None and same_ds)
        res = runner.run_stage("fit.compare_synergies", ds_a, {"a": la, "b": lb, "components": K, "retarget_onto": retarget_onto, "steps": steps,
                                                                 "align_fingers": bool(align_fingers and retarget_onto)},
                               [pa_, pb_], compute, force=force, path_vars={"pair": f"{la}__{lb}"}, key=f"{la}__{lb}", log=ui.info)
        path = res.outputs["synergy_comparison"]
    else:
        r = compute()
        try:   # a hidden sibling renamed onto --out: nothing half-written, nothing but --out replaced
            io.write_table(path, r.tables["synergy_comparison"], "synergy_comparison", r.metadata.get("synergy_comparison"))
        except OSError as e:
            raise HandpipeError(f"--out {out}: could not write the table ({e.strerror or e}); expected a writable "
                                ".parquet path") from None
    t = io.read_table(path)
    ui.out.print(f"principal angles between the first {K} synergies of {la} and {lb}: "
                 + ", ".join(f"{np.degrees(x):.1f}°" for x in t["principal_angle"])
                 + f"; similarity (mean cos²) {t['subspace_similarity'].iloc[0]:.3f}")
    ui.out.print(f"output: {path}")
