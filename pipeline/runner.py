"""The stage runner: fingerprints, skip-if-unchanged, one-snapshot commits, manifest.

A stage run is
    run_stage("ingest.glove", dataset, params, input_files, compute)
where ``compute()`` (or ``compute(ctx)``, with a ``StageContext`` whose staging directory partition tasks
write their parts into) returns ``StageOutput`` (or a plain ``{table: DataFrame}``).  The run holds the
dataset's writer lock; its outputs are written into the staging area and committed as one new snapshot
(``pipeline/snapshot.py``, docs/datasets.md): after a crash or kill at any moment the dataset is exactly
the old or the new snapshot.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import sys
import time
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Optional, Sequence
from urllib.parse import quote

from handpipe.schemas import load_table_schema

from . import catalog, interrupts, io, snapshot
from .errors import HandpipeError
from .paths import is_path_component

MANIFEST = "manifest.json"
TMP_DIR = ".handpipe/staging"


# importlib.metadata and inspect are imported where used: together they cost about half of the CLI's
# start-up budget (bench/bench_startup.py), and --help needs neither
def handpipe_version() -> str:
    d = _installed().get("handpipe")
    if d is not None:
        return d[0]
    from importlib import metadata

    try:
        return metadata.version("handpipe")
    except metadata.PackageNotFoundError:  # running from a source tree
        return "0+unknown"


_INSTALLED: dict[str, tuple[str, str]] | None = None


def _installed() -> dict[str, tuple[str, str]]:
    """Normalised distribution name -> (version, dist-info path), read off the ``NAME-VERSION.dist-info``
    directory names on ``sys.path`` (the wheel spec's escaped names), first match winning as in importlib.
    One directory listing per path entry: ``importlib.metadata`` took ~40 ms of every command's commit for the
    20 versions the manifest records (its first use, and one METADATA parse per name); anything not found here
    still goes through it."""
    global _INSTALLED
    if _INSTALLED is None:
        import re

        found: dict[str, tuple[str, str]] = {}
        for entry in sys.path:
            try:
                names = os.listdir(entry or ".")
            except OSError:
                continue
            for n in names:
                stem = n[: -len(".dist-info")]
                if n.endswith(".dist-info") and stem.count("-") == 1:
                    name, version = stem.split("-")
                    found.setdefault(re.sub(r"[-_.]+", "-", name).lower(), (version, os.path.join(entry or ".", n)))
        _INSTALLED = found
    return _INSTALLED


def _runtime_requirements() -> list[str]:
    """Names of handpipe's declared runtime dependencies (pyproject ``dependencies``, no extras)."""
    import re

    d = _installed().get("handpipe")
    reqs: list[str] | None = None
    if d is not None:
        try:
            with open(os.path.join(d[1], "METADATA"), encoding="utf-8") as f:
                reqs = [line[len("Requires-Dist:"):].strip() for line in f if line.startswith("Requires-Dist:")]
        except OSError:
            reqs = None
    if reqs is None:
        from importlib import metadata

        try:
            reqs = metadata.requires("handpipe") or []
        except metadata.PackageNotFoundError:
            return []
    return sorted({re.split(r"[\s;<>=!~\[(]", r, maxsplit=1)[0] for r in reqs if "extra ==" not in r})


def host_info() -> dict[str, Any]:
    import platform

    return {"platform": platform.platform(), "cpus": os.cpu_count()}


def dependency_versions() -> dict[str, str]:
    """Python and every declared runtime dependency (all of them touch data or how it is read/written)."""
    import platform
    import re

    out = {"python": platform.python_version()}
    for d in _runtime_requirements():
        hit = _installed().get(re.sub(r"[-_.]+", "-", d).lower())
        if hit is not None:
            out[d] = hit[0]
            continue
        from importlib import metadata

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
class Replace:
    """Incremental write: replace the rows of the table whose ``columns`` take one of ``keys``, keep all others.

    ``keys`` are tuples of strings (ids as stored), e.g. the (subject, session, trial) of the recordings a
    command read.  Tables not named in ``StageOutput.replace`` are replaced whole.
    """
    columns: tuple[str, ...]
    keys: set[tuple[str, ...]]
    unit: str = "partition"   # what a key is called in the printed summary ("recording", "subject")
    # the table-level fields of the extra metadata rebuilt from its merged per-recording records
    # (``io.merge_extra``); None: those fields are the new run's
    summarise: Optional[Callable[[list[dict]], dict]] = None


@dataclass
class StageOutput:
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    # table name -> extra metadata stored in its Parquet footer (e.g. the PCA mean posture)
    metadata: dict[str, dict[str, Any]] = field(default_factory=dict)
    # summary printed by the CLI and kept in the manifest (e.g. {"quarantined": 3})
    summary: dict[str, Any] = field(default_factory=dict)
    # extra files to place in the dataset: relative path -> bytes
    files: dict[str, bytes] = field(default_factory=dict)
    # table name -> complete table root (directory of parts written with io.write_part) inside ctx.staging
    staged: dict[str, Path] = field(default_factory=dict)
    # table name -> which rows of the existing table this output replaces (the others are kept)
    replace: dict[str, Replace] = field(default_factory=dict)
    # table name -> {part path in the table: digest (io.part_digest_file)} of staged parts, as their tasks hashed them while writing
    # (io.write_part(digest=True)): the commit then does not read the parts back to hash them
    staged_hashes: dict[str, dict[str, str]] = field(default_factory=dict)


@dataclass
class StageContext:
    """What a ``compute(ctx)`` gets: a fresh staging directory inside the dataset (same filesystem)."""
    staging: Path
    rels: dict[str, str]   # output table name -> path relative to the dataset

    def table_root(self, table: str) -> Path:
        """The staged root of ``table`` (its directory of parts): what ``StageOutput.staged`` names."""
        if table not in self.rels:
            raise RuntimeError(f"table {table!r} is not an output of this stage; declare it in pipeline/catalog.py")
        return self.staging / self.rels[table]

    def part_path(self, table: str, index: int, partition: dict[str, str] | None = None) -> Path:
        """Path of part file ``index`` of ``table`` in the staging area (hive sub-directories from ``partition``)."""
        if table not in self.rels:
            raise RuntimeError(f"table {table!r} is not an output of this stage; declare it in pipeline/catalog.py")
        d = self.staging / self.rels[table]
        for k, v in (partition or {}).items():
            d = d / f"{k}={quote(str(v), safe='')}"
        return d / f"part-{index:05d}.parquet"


@dataclass
class RunResult:
    stage: str
    skipped: bool
    outputs: dict[str, Path]
    rows: dict[str, int]
    summary: dict[str, Any]
    seconds: float
    # table name -> {"added": n, "replaced": n, "kept": n, "unit": ...} for incremental writes
    merged: dict[str, dict[str, Any]] = field(default_factory=dict)
    snapshot: int | None = None


# the dataset a command is writing and the snapshot it started from (the CLI's interrupt message uses it)
ACTIVE: dict[str, Any] = {}
# default seconds a writer waits for the dataset lock (the CLI's --wait sets it)
LOCK_WAIT = 10.0


# datasets this command took the writer lock of before reading them (``hold_writer_lock``): (dataset, lock, what the
# lock created: the dataset folder, its .handpipe folder, or None)
_HELD: list[tuple[Path, Any, Path | None]] = []


def hold_writer_lock(dataset: Path | str, log: Callable[[str], None] = lambda s: None, wait: float | None = None) -> None:
    """Take ``dataset``'s writer lock now, for the rest of the command (``release_writer_locks``, which the CLI calls
    at its end), before the command reads anything of it: a command that reads tables or their metadata before
    ``run_stage`` (plans, checks, incremental numbering) then reads the snapshot it will commit on top of, not one that
    another writer replaced while this one waited for the lock.  ``run_stage`` refuses a run whose earlier reads came
    from an older snapshot than the one current under the lock."""
    dataset = Path(dataset)
    if snapshot.holds_lock(dataset):
        return
    created = dataset if not dataset.exists() else snapshot.meta_dir(dataset) if not snapshot.meta_dir(dataset).exists() else None
    lock = snapshot.writer_lock(dataset, LOCK_WAIT if wait is None else wait, log=log)
    lock.__enter__()
    _HELD.append((dataset, lock, created))
    # a read before the lock (e.g. whether the folder is a dataset at all) pinned what was current then
    held = snapshot.held_pin(dataset)
    if held is not None and held.snapshot != snapshot.current_id(dataset):
        snapshot.release_pin(dataset)


def release_writer_locks() -> None:
    """Release the locks of ``hold_writer_lock``; the folder a lock created (the dataset, or its ``.handpipe`` in a
    folder of plain tables) is removed again when the command committed nothing (a failed or refused command leaves
    nothing behind)."""
    while _HELD:
        dataset, lock, created = _HELD.pop()
        try:
            if created is not None and snapshot.current_id(dataset) is None:
                shutil.rmtree(created, ignore_errors=True)
        finally:
            lock.__exit__(None, None, None)


def load_manifest(dataset: Path) -> dict[str, Any]:
    """The manifest of the snapshot this process reads (``DS/manifest.json``)."""
    dataset = Path(dataset)
    if snapshot.is_snapshot_dataset(dataset):
        p = snapshot.reading_pin(dataset)
        return snapshot.read_manifest(dataset, p.snapshot if p else None)
    if (d := snapshot.damage(dataset)) is not None:   # its `current` link lost: not an empty dataset
        raise snapshot.DamagedError(d.line(dataset))
    return snapshot.read_manifest(dataset)


def last_run(dataset: Path, stage: str, key: str | None = None, manifest: dict[str, Any] | None = None) -> dict[str, Any] | None:
    for run in reversed((manifest or load_manifest(dataset))["runs"]):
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


_PREHASHED: dict[str, tuple[Any, tuple[int, int]]] = {}   # resolved path -> (future of its record, (size, mtime_ns))


def _stat_key(p: Path) -> tuple[int, int]:
    st = p.stat()
    return st.st_size, st.st_mtime_ns


def prehash(paths: Iterable[Path]) -> None:
    """Start hashing input files now, in a background thread (file reads and hashlib release the GIL).  A command
    calls it as soon as it knows its inputs: the hashing then overlaps the command's start-up (imports, argument
    checks, planning; one core is idle then) instead of taking CPU from its work.  ``run_stage`` takes these
    records; a file changed since is hashed again."""
    from concurrent.futures import ThreadPoolExecutor

    todo = []
    for p in paths:
        p = Path(p)
        if p.is_file() and str(p.resolve()) not in _PREHASHED:
            todo.append(p.resolve())
    if not todo:
        return
    ex = ThreadPoolExecutor(max_workers=1)
    for p in todo:
        _PREHASHED[str(p)] = (ex.submit(io.file_record, p), _stat_key(p))
    ex.shutdown(wait=False)


def _record(p: Path) -> dict[str, Any]:
    hit = _PREHASHED.pop(str(Path(p).resolve()), None)
    if hit is not None:
        fut, key = hit
        try:
            rec = fut.result()
            if _stat_key(Path(rec["path"])) == key:
                return rec
        except OSError:
            pass   # hashed again below: the error, if any, comes from there
    return io.file_record(p)


def _hash_inputs(paths: list[Path]) -> list[dict[str, Any]]:
    """Input records (path, size, sha256); many files are hashed on all cores (hashlib releases the GIL)."""
    if len(paths) < 8:
        return [_record(p) for p in paths]
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as ex:
        return list(ex.map(_record, paths))


def _legacy_rels(dataset: Path) -> list[str]:
    out = []
    for ref in catalog.TABLES.values():
        if "{" in ref.path:
            pattern = re.sub(r"\{[^}]*\}", "*", ref.path)
            out += [p.relative_to(dataset).as_posix() for p in dataset.glob(pattern)]
        else:
            out.append(ref.path)
    return out


def prepare_dataset(dataset: Path, log: Callable[[str], None] = lambda s: None) -> list[tuple[Path, str]]:
    """Holding the writer lock: remove what interrupted runs left, import a dataset of an older handpipe."""
    done = snapshot.recover(dataset)
    if snapshot.migrate_legacy(dataset, _legacy_rels(dataset)) is not None:
        log(f"{dataset}: imported the tables of an older handpipe as snapshot 1")
        snapshot.recover(dataset)
    if done:
        log(f"{dataset}: removed {len(done)} leftover(s) of interrupted runs")
    return done


def _compute_takes_ctx(compute: Callable) -> bool:
    import inspect

    try:
        params = [p for p in inspect.signature(compute).parameters.values()
                  if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) and p.default is p.empty]
    except (TypeError, ValueError):
        return False
    return len(params) == 1


def run_stage(
    stage: str,
    dataset: Path | str,
    params: dict[str, Any],
    input_files: Iterable[Path],
    compute: Callable[..., StageOutput | dict[str, pd.DataFrame]],
    *,
    force: bool = False,
    input_tables: Sequence[str] = (),
    path_vars: dict[str, str] | None = None,
    key: str | None = None,
    log: Callable[[str], None] = lambda s: None,
    wait: float | None = None,
) -> RunResult:
    """Run ``compute`` as stage ``stage`` of ``dataset`` unless nothing changed, and commit its outputs as one snapshot.

    ``compute()`` or ``compute(ctx: StageContext)`` returns a ``StageOutput`` (or ``{table: DataFrame}``).
    ``input_tables`` names catalog tables of the dataset that the stage reads (the hashes of the versions
    this process reads enter the fingerprint). ``path_vars`` fill the ``{placeholders}`` of output paths;
    ``key`` distinguishes several runs of one stage in the manifest (e.g. one per robot). The dataset's
    writer lock is held from the skip check to the commit (``wait``: seconds to wait for another writer); a caller that
    reads the dataset before takes it first (``hold_writer_lock``), else a snapshot committed meanwhile refuses the run.
    """
    spec = catalog.STAGES[stage]
    undeclared = sorted(set(input_tables) - set(spec.inputs))
    if undeclared:  # a programming error: the catalog is the one declaration of what a stage reads
        raise RuntimeError(f"stage {stage} reads undeclared tables {undeclared}; declare them in pipeline/catalog.py")
    dataset = Path(dataset)
    path_vars = path_vars or {}
    for k, v in path_vars.items():   # each fills one path component inside the dataset: never a way out of it
        if not is_path_component(str(v)):
            raise HandpipeError(f"{stage}: expected a {k} name usable as one folder entry (no '/', not '.', '..' or "
                                f"starting with '.'), found {v!r}; nothing was written")
    t0 = time.perf_counter()
    # the inputs are hashed in a background thread (hashlib releases the GIL): a run that cannot be skipped (no
    # earlier run of the stage, other parameters, --force) computes meanwhile, and joins the hashes before committing
    from concurrent.futures import ThreadPoolExecutor

    hasher = ThreadPoolExecutor(max_workers=1)
    hashing = hasher.submit(_hash_inputs, [Path(p) for p in input_files])
    hasher.shutdown(wait=False)
    created = not dataset.exists()
    rels = {n: ref.resolve(**path_vars) for n, ref in spec.outputs.items()}
    out_paths = {n: dataset / r for n, r in rels.items()}
    ACTIVE.clear()
    ACTIVE.update(dataset=dataset, before=None, writing=False)
    try:
        with snapshot.session(), snapshot.writer_lock(dataset, LOCK_WAIT if wait is None else wait, log=log):
            held = snapshot.held_pin(dataset)
            if held is not None and held.snapshot != snapshot.current_id(dataset):
                # this process read the dataset before the lock, and another writer committed since (while this one
                # waited): what it read (and would pair its outputs with) is not the snapshot it would commit on top of
                raise HandpipeError(
                    f"{dataset}: expected the snapshot this command read ({held.snapshot}) to be current when it got the "
                    f"writer lock, found snapshot {snapshot.current_id(dataset)} committed by another writer meanwhile; "
                    f"nothing was written (run the command again)")
            prepare_dataset(dataset, log)
            pin = snapshot.pin(dataset)
            ACTIVE["before"] = pin.snapshot if pin else 0
            manifest = snapshot.read_manifest(dataset, pin.snapshot) if pin else {"runs": [], "entries": {}}
            entries_now = manifest.get("entries", {})
            table_hashes = {}
            for name in input_tables:
                rel = catalog.TABLES[name].resolve(**path_vars)
                if rel in entries_now:
                    table_hashes[name] = entries_now[rel]["sha256"]
                elif io.table_exists(dataset / rel):
                    table_hashes[name] = io.table_fingerprint(dataset / rel)
            prev = last_run(dataset, stage, key, manifest)
            may_skip = prev is not None and not force and _canonical(prev.get("parameters")) == _canonical(params)
            files = hashing.result() if may_skip else None
            fp = fingerprint(stage, params, files, table_hashes) if files is not None else None
            damaged = None
            if may_skip and prev.get("fingerprint") == fp:
                damaged = _damaged_outputs(dataset, entries_now, [o["path"] for o in prev["outputs"].values()]
                                           + list(prev.get("extra_files") or []))
                if damaged:
                    log(f"{stage}: inputs and parameters unchanged since {prev['finished']}, but its outputs are not "
                        f"intact ({damaged}); running it again")
            if may_skip and prev.get("fingerprint") == fp and not damaged:
                log(f"{stage}: inputs and parameters unchanged since {prev['finished']}; skipped (use --force to re-run)")
                return RunResult(stage, True, {n: dataset / o["path"] for n, o in prev["outputs"].items()},
                                 {n: o["rows"] for n, o in prev["outputs"].items()}, prev.get("summary", {}), 0.0,
                                 snapshot=pin.snapshot if pin else None)
            started = datetime.now(timezone.utc)
            run_id = snapshot.new_run_id()
            staging = snapshot.staging_dir(dataset, run_id)
            ACTIVE["writing"] = True
            staging.mkdir(parents=True)
            ACTIVE["writing"] = False   # an OSError while computing is about an input, not the dataset
            try:
                ctx = StageContext(staging, rels)
                result = compute(ctx) if _compute_takes_ctx(compute) else compute()
                interrupts.check()   # a Ctrl-C that library code swallowed while computing stops the run here
                if files is None:
                    files = hashing.result()
                    fp = fingerprint(stage, params, files, table_hashes)
                if not isinstance(result, StageOutput):
                    result = StageOutput(tables=dict(result))
                unknown = (set(result.tables) | set(result.staged)) - set(spec.outputs)
                if unknown:
                    raise RuntimeError(f"stage {stage} produced undeclared tables {sorted(unknown)}; declare them in pipeline/catalog.py")
                t_compute = time.perf_counter() - t0
                ACTIVE["writing"] = True
                entries, rows, merged = _stage_outputs(dataset, staging, spec, rels, result, entries_now, run_id)
                snapshot.fault_point(1)

                def make_manifest(prev_m: dict[str, Any], records: dict[str, dict[str, Any]]) -> dict[str, Any]:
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
                        "input_snapshot": pin.snapshot if pin else None,
                        "outputs": {n: {"path": rels[n], "rows": rows[n], "sha256": records[rels[n]]["sha256"]} for n in rows},
                        "merged": merged,
                        "extra_files": sorted(result.files),
                        "summary": result.summary,
                        "timings_s": {"compute": round(t_compute, 4), "total": round(time.perf_counter() - t0, 4)},
                        "handpipe_version": handpipe_version(),
                        "handpipe_source_sha256": source_hash(),
                        "dependencies": dependency_versions(),
                        "host": host_info(),
                    }
                    return {**prev_m, "handpipe_manifest": 1, "runs": list(prev_m.get("runs", [])) + [record]}

                interrupts.check()
                n = snapshot.commit(dataset, run_id, entries, make_manifest)
            finally:
                shutil.rmtree(staging, ignore_errors=True)
                for d in (staging.parent,):
                    try:
                        d.rmdir()
                    except OSError:
                        pass
            snapshot.release_pin(dataset)
            snapshot.pin(dataset)
            snapshot.recover(dataset)   # old snapshots and objects nobody reads any more
            snapshot.fault_point(7)
    except BaseException as e:
        now = snapshot.current_id(dataset)
        if created and now is None:
            shutil.rmtree(dataset, ignore_errors=True)   # nothing was committed into the new dataset: leave nothing
        if isinstance(e, OSError) and ACTIVE.get("writing"):
            where = e.filename or dataset
            state = (f"{dataset} unchanged" + (f" (snapshot {now})" if now else "")) if now == (ACTIVE.get("before") or None) \
                else f"{dataset} committed as snapshot {now}"
            raise HandpipeError(f"{where}: {e.strerror or e} while writing; {state}") from e
        raise
    log(f"{stage}: wrote " + ", ".join(f"{t} ({rows[t]} rows)" for t in sorted(rows)) + f" (snapshot {n})")
    return RunResult(stage, False, {k: out_paths[k] for k in rows}, rows, result.summary, time.perf_counter() - t0,
                     merged=merged, snapshot=n)


def _damaged_outputs(dataset: Path, entries: dict[str, Any], rels: list[str]) -> str | None:
    """Why the committed outputs ``rels`` of a run are not intact, or None: every file the manifest lists for them
    exists with the size it recorded (no data read; ``handpipe dataset check --deep`` compares the contents)."""
    for rel in rels:
        rec = entries.get(rel)
        if rec is None:
            if not io.table_exists(dataset / rel) and not (dataset / rel).is_file():
                return f"{dataset / rel} is missing"
            continue
        root = snapshot.meta_dir(dataset) / "objects" / rec["object"] / rel
        sizes = rec.get("sizes") or {}
        for f in rec.get("files", {}):
            p = root if root.is_file() else root / f
            shown = dataset / rel if root.is_file() else dataset / rel / f
            try:
                size = p.stat().st_size
            except OSError:
                return f"{shown} is missing"
            if f in sizes and sizes[f] != size:
                return f"{shown} has {size} bytes, its run wrote {sizes[f]}"
    return None


def _stage_outputs(dataset: Path, staging: Path, spec: catalog.StageSpec, rels: dict[str, str], result: StageOutput,
                   entries_now: dict[str, Any], run_id: str) -> tuple[list[snapshot.Entry], dict[str, int], dict[str, Any]]:
    """Write DataFrame outputs into the staging area, check staged ones from their footers, merge incremental ones."""
    entries: list[snapshot.Entry] = []
    rows: dict[str, int] = {}
    merged: dict[str, Any] = {}
    for name in list(result.tables) + [n for n in result.staged if n not in result.tables]:
        ref = spec.outputs[name]
        rel = rels[name]
        target = staging / rel
        schema = load_table_schema(ref.schema)
        if name in result.tables:
            if name in result.staged:
                raise RuntimeError(f"stage {spec.name}: table {name!r} given both as a DataFrame and as staged parts")
            io.write_table(target, result.tables[name], schema, result.metadata.get(name), atomic=False)
        else:
            src = Path(result.staged[name])
            if not src.resolve().is_relative_to(staging.resolve()):
                raise RuntimeError(f"stage {spec.name}: staged table {name!r} at {src} is outside ctx.staging {staging}")
            if src.resolve() != target.resolve():
                if os.path.lexists(target):
                    raise RuntimeError(f"stage {spec.name}: staged table {name!r}: {target} is already taken")
                target.parent.mkdir(parents=True, exist_ok=True)
                os.replace(src, target)
            if not os.path.exists(target):
                # a partitioned task that produced no rows at all: an empty table
                io.write_table(target, schema_empty_frame(schema), schema, atomic=False)
        e = snapshot.Entry(rel, "table", schema.name)
        io.check_staged(target, schema)
        rep = result.replace.get(name)
        old = entries_now.get(rel)
        if rep is not None and old is not None:
            old_root = snapshot.meta_dir(dataset) / "objects" / old["object"] / rel
            merged[name] = io.merge_into(target, old_root, schema, rep.columns, rep.keys, run_id, e, old.get("files", {}),
                                         summarise=rep.summarise)
            merged[name]["unit"] = rep.unit
        elif name in result.staged_hashes:
            known = result.staged_hashes[name]
            e.files.update({f: known[f] for f in snapshot.list_files(target) if f in known})
        e.rows = io.count_rows(target)
        rows[name] = e.rows
        entries.append(e)
    for rel, data in result.files.items():
        p = staging / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
        entries.append(snapshot.Entry(rel, "file"))
    return entries, rows, merged


def schema_empty_frame(schema) -> pd.DataFrame:
    import pandas as pd

    return pd.DataFrame({c.name: pd.Series(dtype=io.PANDAS_EMPTY.get(c.dtype, object)) for c in schema.columns})


# where partition tasks run (local pool or Dask): pipeline/executors.py; re-exported for the commands
from .executors import SCHEDULER_ENV, _worker_init, partition_executor, resolve_scheduler, run_partitions  # noqa: E402,F401

if TYPE_CHECKING:  # for annotations only: the modules are imported inside the functions that use them
    import pandas as pd


def map_partitions(fn: Callable[[Any], Any], items: Sequence[Any], jobs: int = 1,
                   progress: Callable[[int], None] | None = None, scheduler: str | None = None) -> list[Any]:
    """Apply ``fn`` to independent partitions (order kept): on ``jobs`` local processes, or on the Dask
    cluster ``scheduler`` (see ``partition_executor``).  ``fn`` must be a module-level function so it pickles."""
    with partition_executor(jobs, scheduler, len(items)) as ex:
        return run_partitions(ex, fn, items, progress)


def write_outputs(out: Path, result: StageOutput, stage: str, log: Callable[[str], None] = lambda s: None) -> dict[str, Path]:
    """Write a stage's tables and files flat into folder ``out`` (no manifest): all are staged in
    ``out/.handpipe-tmp/`` first and then renamed into place, so nothing half-written is ever visible."""
    spec = catalog.STAGES[stage]
    out = Path(out)
    tmp_dir = snapshot.LEGACY_TMP   # a plain folder, not a snapshot dataset
    tmp_root = out / tmp_dir / uuid.uuid4().hex[:12]
    tmp_root.mkdir(parents=True)
    staged: list[tuple[str, Path, Path]] = []
    try:
        for name, df in result.tables.items():
            base = Path(spec.outputs[name].path).name
            io.write_table(tmp_root / base, df, load_table_schema(spec.outputs[name].schema), result.metadata.get(name), atomic=False)
            staged.append((name, tmp_root / base, out / base))
        for rel, data in result.files.items():
            base = Path(rel).name
            (tmp_root / base).write_bytes(data)
            staged.append((Path(rel).stem, tmp_root / base, out / base))
        interrupts.check()   # nothing renamed into place after a Ctrl-C that library code swallowed
        for _, tmp, final in staged:
            io.replace_path(tmp, final)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
        try:
            (out / tmp_dir).rmdir()
        except OSError:
            pass
    import pyarrow.parquet as pq

    for name, _, final in staged:
        rows = len(result.tables[name]) if name in result.tables else pq.ParquetFile(final).metadata.num_rows
        log(f"wrote {final} ({rows} rows)")
    return {name: final for name, _, final in staged}


