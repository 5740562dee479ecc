"""The stage runner: fingerprints, skip-if-unchanged, atomic outputs, manifest.

A stage run is
    run_stage("ingest.glove", dataset, params, input_files, compute)
where ``compute()`` returns ``StageOutput`` (or a plain ``{table: DataFrame}``).  A ``compute(ctx)``
gets a ``StageContext`` whose staging directory its partition tasks write their Parquet parts into
(``ctx.part_path``, ``io.write_part``); it names the finished table roots in ``StageOutput.staged``.
All outputs are first written under ``DATASET/.handpipe-tmp/<run id>/`` and
then renamed into place; the manifest is rewritten (atomically) only after
every output is in place, so it never describes tables that are not there.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import shutil
import sys
import time
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import pandas as pd

from handpipe.schemas import load_table_schema

from . import catalog, io
from .errors import HandpipeError

MANIFEST = "manifest.json"
TMP_DIR = ".handpipe-tmp"
def handpipe_version() -> str:
    try:
        return metadata.version("handpipe")
    except metadata.PackageNotFoundError:  # running from a source tree
        return "0+unknown"


def _runtime_requirements() -> list[str]:
    """Names of handpipe's declared runtime dependencies (pyproject ``dependencies``, no extras)."""
    import re

    try:
        reqs = metadata.requires("handpipe") or []
    except metadata.PackageNotFoundError:
        return []
    return sorted({re.split(r"[\s;<>=!~\[(]", r, maxsplit=1)[0] for r in reqs if "extra ==" not in r})


def dependency_versions() -> dict[str, str]:
    """Python and every declared runtime dependency (all of them touch data or how it is read/written)."""
    out = {"python": platform.python_version()}
    for d in _runtime_requirements():
        try:
            out[d] = metadata.version(d)
        except metadata.PackageNotFoundError:
            pass
    return out


_SOURCE_HASH: str | None = None


def source_hash() -> str:
    """sha256 over handpipe's own code and shipped data (path + bytes of every file of the three packages).

    Enters every stage fingerprint, so an edited stage (or schema, hand model, layout) re-runs instead of
    being skipped with tables computed by the old code; the version string alone does not change on edits.
    """
    global _SOURCE_HASH
    if _SOURCE_HASH is None:
        import handpipe.pipeline as _p
        import handpipe.schemas as _sc
        import handpipe.stages as _st

        _SOURCE_HASH = tree_hash({m.__name__: Path(m.__file__).resolve().parent for m in (_p, _st, _sc)})
    return _SOURCE_HASH


def tree_hash(roots: dict[str, Path]) -> str:
    """sha256 over (label/relative path, bytes) of every file under each root, in a stable order."""
    h = hashlib.sha256()
    for label, root in sorted(roots.items()):
        for f in sorted(root.rglob("*")):
            if f.is_file() and "__pycache__" not in f.parts and f.suffix not in (".pyc", ".pyo"):
                h.update(f"{label}/{f.relative_to(root).as_posix()}".encode() + b"\0")
                h.update(f.read_bytes())
    return h.hexdigest()


@dataclass
class StageOutput:
    tables: dict[str, pd.DataFrame]
    # table name -> extra metadata stored in its Parquet footer (e.g. the PCA mean posture)
    metadata: dict[str, dict[str, Any]] = field(default_factory=dict)
    # summary printed by the CLI and kept in the manifest (e.g. {"quarantined": 3})
    summary: dict[str, Any] = field(default_factory=dict)
    # extra files to place in the dataset: relative path -> bytes
    files: dict[str, bytes] = field(default_factory=dict)
    # table name -> a complete table root of Parquet parts already written under ``ctx.staging``
    # (by partition tasks, through ``StageContext.part_path`` and ``io.write_part``)
    staged: dict[str, Path] = field(default_factory=dict)


@dataclass(frozen=True)
class StageContext:
    """What ``compute(ctx)`` gets: a fresh staging directory inside the dataset (same filesystem, so the
    commit is a rename), created before ``compute`` runs and removed after the run."""

    staging: Path

    def table_root(self, table: str) -> Path:
        """The staged root of ``table`` (a directory of part files): what ``StageOutput.staged`` names."""
        return self.staging / "parts" / table

    def part_path(self, table: str, index: int, partition: dict[str, str] | None = None) -> Path:
        """Path of part file number ``index`` of ``table``, under hive directories ``k=v`` of ``partition``."""
        from urllib.parse import quote

        sub = [f"{k}={quote(str(v), safe='')}" for k, v in (partition or {}).items()]
        return self.table_root(table).joinpath(*sub, f"part-{index:05d}.parquet")


@dataclass
class RunResult:
    stage: str
    skipped: bool
    outputs: dict[str, Path]
    rows: dict[str, int]
    summary: dict[str, Any]
    seconds: float


def load_manifest(dataset: Path) -> dict[str, Any]:
    p = Path(dataset) / MANIFEST
    if not p.exists():
        return {"handpipe_manifest": 1, "runs": []}
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise HandpipeError(f"{p}:{e.lineno}: expected a JSON manifest, found invalid JSON ({e.msg}); move it away to start a fresh one") from e


def last_run(dataset: Path, stage: str, key: str | None = None) -> dict[str, Any] | None:
    for run in reversed(load_manifest(dataset)["runs"]):
        if run["stage"] == stage and (key is None or run.get("key") == key):
            return run
    return None


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, default=str)


def fingerprint(stage: str, params: dict[str, Any], inputs: Sequence[dict[str, Any]], input_tables: dict[str, str]) -> str:
    h = hashlib.sha256()
    h.update(stage.encode())
    h.update(_canonical(params).encode())
    h.update(_canonical([(i["path"], i["sha256"]) for i in inputs]).encode())
    h.update(_canonical(input_tables).encode())
    h.update(handpipe_version().encode())
    h.update(source_hash().encode())
    return h.hexdigest()


def _hash_inputs(paths: list[Path]) -> list[dict[str, Any]]:
    """Input records (path, size, sha256); many files are hashed on all cores (hashlib releases the GIL)."""
    if len(paths) < 8:
        return [io.file_record(p) for p in paths]
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as ex:
        return list(ex.map(io.file_record, paths))


def run_stage(
    stage: str,
    dataset: Path | str,
    params: dict[str, Any],
    input_files: Iterable[Path],
    compute: Callable[[], StageOutput | dict[str, pd.DataFrame]],
    *,
    force: bool = False,
    input_tables: Sequence[str] = (),
    path_vars: dict[str, str] | None = None,
    key: str | None = None,
    log: Callable[[str], None] = lambda s: None,
) -> RunResult:
    """Run ``compute`` as stage ``stage`` of ``dataset`` unless nothing changed.

    ``input_tables`` names catalog tables of the dataset that the stage reads
    (their content hashes enter the fingerprint). ``path_vars`` fill the
    ``{placeholders}`` of output paths; ``key`` distinguishes several runs of
    one stage in the manifest (e.g. one per robot).
    """
    spec = catalog.STAGES[stage]
    dataset = Path(dataset)
    path_vars = path_vars or {}
    t0 = time.perf_counter()
    files = _hash_inputs([Path(p) for p in input_files])
    table_hashes = {}
    for name in input_tables:
        p = dataset / catalog.TABLES[name].resolve(**path_vars)
        if io.table_exists(p):
            table_hashes[name] = io.table_fingerprint(p)
    fp = fingerprint(stage, params, files, table_hashes)
    out_paths = {n: dataset / ref.resolve(**path_vars) for n, ref in spec.outputs.items()}

    prev = last_run(dataset, stage, key) if dataset.exists() else None
    if prev and not force and prev.get("fingerprint") == fp and all(
        io.table_exists(dataset / o["path"]) for o in prev["outputs"].values()
    ):
        log(f"{stage}: inputs and parameters unchanged since {prev['finished']}; skipped (use --force to re-run)")
        return RunResult(stage, True, {n: dataset / o["path"] for n, o in prev["outputs"].items()},
                         {n: o["rows"] for n, o in prev["outputs"].items()}, prev.get("summary", {}), 0.0)

    started = datetime.now(timezone.utc)
    created = not dataset.exists()
    tmp_root = dataset / TMP_DIR / uuid.uuid4().hex[:12]
    rows: dict[str, int] = {}
    try:
        result = _call_compute(compute, tmp_root)
        if not isinstance(result, StageOutput):
            result = StageOutput(tables=dict(result))
        unknown = (set(result.tables) | set(result.staged)) - set(spec.outputs)
        if unknown:
            raise RuntimeError(f"stage {stage} produced undeclared tables {sorted(unknown)}; declare them in pipeline/catalog.py")
        t_compute = time.perf_counter() - t0
        tmp_root.mkdir(parents=True, exist_ok=True)
        staged: list[tuple[Path, Path]] = []
        for name, root in result.staged.items():
            ref = spec.outputs[name]
            rows[name] = _staged_rows(Path(root), load_table_schema(ref.schema))
            staged.append((Path(root), dataset / ref.resolve(**path_vars)))
        for name, df in result.tables.items():
            ref = spec.outputs[name]
            rel = ref.resolve(**path_vars)
            tmp = tmp_root / rel
            rows[name] = io.write_table(tmp, df, load_table_schema(ref.schema), result.metadata.get(name), atomic=False)
            staged.append((tmp, dataset / rel))
        for rel, data in result.files.items():
            tmp = tmp_root / rel
            tmp.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_bytes(data)
            staged.append((tmp, dataset / rel))
        for tmp, final in staged:
            io.replace_path(tmp, final)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
        for d in (dataset / TMP_DIR, *((dataset,) if created else ())):  # a failed first run leaves no empty dataset
            try:
                d.rmdir()
            except OSError:
                pass

    record = {
        "stage": stage,
        "key": key,
        "command": spec.command,
        "argv": sys.argv[1:],
        "started": started.isoformat(timespec="seconds"),
        "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "fingerprint": fp,
        "parameters": params,
        "inputs": files,
        "input_tables": table_hashes,
        "outputs": {n: {"path": spec.outputs[n].resolve(**path_vars), "rows": rows[n]} for n in rows},
        "extra_files": sorted(result.files),
        "summary": result.summary,
        "timings_s": {"compute": round(t_compute, 4), "total": round(time.perf_counter() - t0, 4)},
        "handpipe_version": handpipe_version(),
        "handpipe_source_sha256": source_hash(),
        "dependencies": dependency_versions(),
        "host": {"platform": platform.platform(), "cpus": os.cpu_count()},
    }
    manifest = load_manifest(dataset)
    manifest["runs"].append(record)
    io.write_json_atomic(dataset / MANIFEST, manifest)
    log(f"{stage}: wrote " + ", ".join(f"{n} ({rows[n]} rows)" for n in rows))
    return RunResult(stage, False, {n: out_paths[n] for n in rows}, rows, result.summary, time.perf_counter() - t0)


def _call_compute(compute: Callable[..., Any], staging: Path) -> Any:
    """``compute()`` or, when it takes one parameter, ``compute(StageContext(staging))`` (staging created first)."""
    import inspect

    try:
        n = len(inspect.signature(compute).parameters)
    except (TypeError, ValueError):
        n = 0
    if n == 0:
        return compute()
    staging.mkdir(parents=True, exist_ok=True)
    return compute(StageContext(staging))


def _staged_rows(root: Path, schema) -> int:
    """Rows of a staged table from its Parquet footers (the data is not read); each footer must carry ``schema``."""
    import pyarrow.parquet as pq

    from handpipe.schemas import schema_from_arrow

    parts = sorted(root.rglob("*.parquet")) if root.is_dir() else []
    if not parts:
        raise RuntimeError(f"staged table {root} holds no Parquet parts")
    n = 0
    for f in parts:
        md = pq.read_metadata(f)
        found = schema_from_arrow(md.schema.to_arrow_schema())
        if found is None or found.name != schema.name:
            raise HandpipeError(f"{f}: expected a part of table {schema.name!r}, found {found.name if found else 'no handpipe schema'!r}")
        n += md.num_rows
    return n


# where partition tasks run (local pool or Dask): pipeline/executors.py; re-exported for the commands
from .executors import SCHEDULER_ENV, partition_executor, resolve_scheduler, run_partitions  # noqa: E402,F401


def map_partitions(fn: Callable[[Any], Any], items: Sequence[Any], jobs: int = 1,
                   progress: Callable[[int], None] | None = None, scheduler: str | None = None) -> list[Any]:
    """Apply ``fn`` to independent partitions (order kept): on ``jobs`` local processes, or on the Dask
    cluster ``scheduler`` (see ``partition_executor``).  ``fn`` must be a module-level function so it pickles."""
    with partition_executor(jobs, scheduler, len(items)) as ex:
        return run_partitions(ex, fn, items, progress)
