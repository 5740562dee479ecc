"""Reading and writing handpipe tables: Parquet with the schema in the metadata.

A table path ending in ``.parquet`` is one file; any other path is a Parquet
dataset directory, hive-partitioned by the schema's ``partition_by`` columns
(``glove/subject=S01/session=1/part-0.parquet``).  Writes go to a temporary
sibling and are renamed into place, so a crash never leaves half a table.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator, Sequence

from handpipe.schemas import SCHEMA_METADATA_KEY, SchemaError, TableSchema, arrow_type, load_table_schema, schema_from_arrow
from handpipe.schemas.files import _tmp_sibling, replace_path, staged_path  # noqa: F401  (io's API)

from .errors import HandpipeError, InputError

if TYPE_CHECKING:  # for annotations only: the modules are imported inside the functions that use them
    import pandas as pd
    import pyarrow as pa




# --------------------------------------------------------------------------- Parquet files of a table, opened or named
def unreadable_parquet(f: Path | str, e: BaseException) -> InputError:
    """The one-line error of a table's Parquet file that pyarrow cannot open or decode (truncated, corrupt, not Parquet)."""
    if isinstance(e, (PermissionError, FileNotFoundError)):
        err = InputError.at(f, None, "a readable Parquet file of the table", f"{type(e).__name__}: {e.strerror or e}")
    else:
        msg = " ".join(str(e).split())
        err = InputError.at(f, None, "a Parquet file", f"a truncated or corrupt one ({msg[:160]})",
                            "in a dataset, run `handpipe dataset check DS`; else rewrite or remove the file")
    err.path = Path(f)   # (dataset check names the damaged file)
    return err


def _arrow_errors() -> tuple[type[BaseException], ...]:
    import pyarrow as pa

    return (pa.ArrowException, OSError, ValueError)


def parquet_file(f: Path | str, **kw: Any):
    """``pq.ParquetFile(f, **kw)``; a file that is no readable Parquet file is ``unreadable_parquet``."""
    import pyarrow.parquet as pq

    try:
        return pq.ParquetFile(f, **kw)
    except _arrow_errors() as e:
        raise unreadable_parquet(f, e) from None


def read_schema(f: Path | str):
    """``pq.read_schema(f)`` (the footer); a file that is no readable Parquet file is ``unreadable_parquet``."""
    import pyarrow.parquet as pq

    try:
        return pq.read_schema(f)
    except _arrow_errors() as e:
        raise unreadable_parquet(f, e) from None


def _guarded_batches(it: Iterator[pa.RecordBatch], error: Callable[[BaseException], Exception]) -> Iterator[pa.RecordBatch]:
    """The batches of ``it``; an Arrow error while one decodes is raised as ``error(e)`` (one line naming the file)."""
    while True:
        try:
            b = next(it)
        except StopIteration:
            return
        except _arrow_errors() as e:
            raise error(e) from None
        yield b


def iter_parquet_batches(pf, f: Path | str, **kw: Any) -> Iterator[pa.RecordBatch]:
    """``pf.iter_batches(**kw)``, a page that does not decode being ``unreadable_parquet`` of ``f``."""
    yield from _guarded_batches(pf.iter_batches(**kw), lambda e: unreadable_parquet(f, e))


def _read_pf(pf, f: Path | str, **kw: Any) -> pa.Table:
    """``pf.read(**kw)`` of an open ``pq.ParquetFile`` of ``f``, pages that do not decode being ``unreadable_parquet``."""
    try:
        return pf.read(**kw)
    except _arrow_errors() as e:
        raise unreadable_parquet(f, e) from None


def _read_whole(f: Path | str, **kw: Any) -> pa.Table:
    """``pq.read_table(f, **kw)`` of one file, an unreadable one being ``unreadable_parquet``."""
    import pyarrow.parquet as pq

    try:
        return pq.read_table(f, **kw)
    except _arrow_errors() as e:
        raise unreadable_parquet(f, e) from None


def write_json_atomic(path: Path, obj: Any) -> None:
    with staged_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False, default=str) + "\n")


def _arrow_schema(schema: TableSchema, names: list[str], extra_metadata: dict[str, Any] | None) -> pa.Schema:
    """The Arrow schema of these columns, with the stage's extra metadata beside the schema's own."""
    aschema = schema.arrow_schema(names)
    if extra_metadata:
        meta = dict(aschema.metadata)
        meta[b"handpipe.extra"] = json.dumps(extra_metadata, default=str).encode()
        aschema = aschema.with_metadata(meta)
    return aschema


def to_arrow(df: pd.DataFrame, schema: TableSchema, extra_metadata: dict[str, Any] | None = None) -> pa.Table:
    """Validate and convert column by column (no intermediate DataFrame copy)."""
    import pandas as pd
    import pyarrow as pa

    schema.validate(df)
    names = schema.column_names + [c for c in df.columns if c not in schema.column_names]
    aschema = _arrow_schema(schema, names, extra_metadata)
    arrays = []
    for field in aschema:
        col = df[field.name]
        if isinstance(col.dtype, pd.CategoricalDtype):
            col = col.astype(object)
        if pa.types.is_integer(field.type) and pd.api.types.is_float_dtype(col):
            col = col.astype("Int64")  # integral floats (validated) with NaN → nullable ints
        arrays.append(pa.Array.from_pandas(col.to_numpy() if col.dtype.kind in "fiub" else col, type=field.type))
    return pa.Table.from_arrays(arrays, schema=aschema)


def write_table(path: Path | str, df: pd.DataFrame | pa.Table, schema: TableSchema | str,
                extra_metadata: dict[str, Any] | None = None, *, atomic: bool = True) -> int:
    """Write ``df`` as table ``schema`` at ``path``; returns the row count."""
    import pyarrow as pa

    path = Path(path)
    if isinstance(schema, str):
        schema = load_table_schema(schema)
    table = arrow_part(df, schema, extra_metadata) if isinstance(df, pa.Table) else to_arrow(df, schema, extra_metadata)

    def write(target: Path) -> None:
        target.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix == ".parquet":
            _write_parquet(table, target)
        else:
            target.mkdir(parents=True, exist_ok=True)
            part = [c for c in schema.partition_by if c in table.column_names]
            if part and table.num_rows:
                _write_partitioned(table, target, part, schema.name)
            else:
                _write_parquet(table, target / "part-0.parquet")

    if atomic:
        with staged_path(path) as tmp:
            write(tmp)
    else:
        write(path)
    return table.num_rows


def write_part(path: Path | str, df: pd.DataFrame | pa.Table, schema: TableSchema | str,
               extra_metadata: dict[str, Any] | None = None, *, digest: bool = False) -> int | tuple[int, str]:
    """One part file of a staged table (``ctx.part_path``): schema and version in the footer as ``write_table``
    writes them, partition columns (in the path) dropped; temp file + rename, so a retried task is idempotent.

    ``df`` may be a pyarrow Table (the partition tasks' hot path: no pandas round trip; its column types are
    checked against the schema).  ``digest=True`` also returns the file's digest (as ``part_digest_file`` gives it), hashed from
    the bytes in memory, so the commit need not read the part back."""
    import pyarrow as pa

    path = Path(path)
    if isinstance(schema, str):
        schema = load_table_schema(schema)
    table = arrow_part(df, schema, extra_metadata) if isinstance(df, pa.Table) else to_arrow(df, schema, extra_metadata)
    in_path = {part.split("=", 1)[0] for part in path.parent.parts if "=" in part}
    drop = [c for c in schema.partition_by if c in in_path and c in table.column_names]
    if drop:
        table = table.drop_columns(drop)
    with staged_path(path) as tmp:
        with open(tmp, "wb") as f:
            # the encoder's pages go to the file and into the hash as they come: no whole-file buffer to grow and
            # copy (−10 % of a part's write time, measured on 135 k glove rows)
            sink = _HashingFile(f)
            _write_parquet(table, sink, part=True)
    if digest:
        return table.num_rows, PART_DIGEST + ":" + sink.hash.hexdigest()
    return table.num_rows


class _HashingFile:
    """A binary file for pyarrow's writer that hashes (``PART_DIGEST``) what is written through it."""

    def __init__(self, f) -> None:
        import xxhash

        self.f, self.hash = f, xxhash.xxh3_128()

    def write(self, b) -> int:
        self.hash.update(b)
        return self.f.write(b)

    def flush(self) -> None:
        self.f.flush()

    def tell(self) -> int:
        return self.f.tell()

    @property
    def closed(self) -> bool:
        return self.f.closed


def arrow_part(table: pa.Table, schema: TableSchema, extra_metadata: dict[str, Any] | None = None) -> pa.Table:
    """``table`` as table ``schema``: columns in schema order (extras after), the schema's Arrow types and footer
    metadata; a missing column, a type that is not the declared one or nulls in a non-nullable column are a
    SchemaError (the checks of ``TableSchema.validate``, from Arrow's own counts: no pass over the data)."""
    import pyarrow as pa

    cols = table.column_names
    names = schema.column_names + [c for c in cols if c not in schema.column_names]
    for c in schema.columns:
        if c.name not in cols:
            raise SchemaError(f"table {schema.name!r} is missing column {c.name!r} ({c.dtype}, unit {c.unit})")
        if not c.nullable and table.column(c.name).null_count:
            raise SchemaError(f"table {schema.name!r} column {c.name!r}: {table.column(c.name).null_count} null values "
                              f"in a non-nullable column")
    extras = [c for c in cols if c not in schema.column_names]
    if extras and schema.extra_columns is None:
        raise SchemaError(f"table {schema.name!r} has unexpected column(s) {extras}; schema {schema.version} allows only "
                          f"{schema.column_names}")
    aschema = _arrow_schema(schema, names, extra_metadata)
    arrays = []
    for field in aschema:
        col = table.column(field.name)
        if col.type != field.type:
            if col.null_count != len(col):   # an all-null column fits any declared type
                raise SchemaError(f"table {schema.name!r} column {field.name!r}: expected {field.type}, found {col.type}")
            col = pa.nulls(len(col), field.type)
        arrays.append(col)
    return pa.Table.from_arrays(arrays, schema=aschema)


# empty columns of a table with no rows (dtype per schema dtype)
PANDAS_EMPTY = {"string": object, "int64": "int64", "int32": "int32", "float64": "float64", "float32": "float32", "bool": bool}


def data_files(root: Path) -> list[Path]:
    """The Parquet files of a table (a file, or a directory's files outside dot/underscore entries)."""
    root = Path(root)
    if root.is_file():
        return [root]
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith((".", "_")))
        out += [Path(dirpath) / f for f in sorted(filenames) if f.endswith(".parquet") and not f.startswith((".", "_"))]
    return out


def count_rows(root: Path) -> int:
    """Rows of a table from its Parquet footers (no data read)."""

    return sum(parquet_file(f).metadata.num_rows for f in data_files(root))


def _path_partitions(f: Path, root: Path) -> dict[str, str]:
    from urllib.parse import unquote

    out = {}
    if f != root:
        for part in f.relative_to(root).parts[:-1]:
            if "=" in part:
                k, v = part.split("=", 1)
                out[k] = unquote(v)
    return out


def check_staged(root: Path, schema: TableSchema) -> None:
    """A staged table's footers say it is ``schema`` (name and columns): checked without reading data."""
    import pyarrow.parquet as pq

    files = data_files(root)
    if not files:
        raise SchemaError(f"{root}: staged table {schema.name!r} has no Parquet files")
    for f in files:
        try:
            stored = pq.read_schema(f)
        except Exception as e:  # noqa: BLE001 — pyarrow raises several types for corrupt files
            raise SchemaError(f"{f}: staged part of table {schema.name!r} is not a readable Parquet file ({e})") from e
        found = schema_from_arrow(stored)
        if found is None or found.name != schema.name:
            raise SchemaError(f"{f}: expected a part of table {schema.name!r} written by io.write_part, found "
                              + (f"table {found.name!r}" if found else "no handpipe schema in the footer"))
        have = set(stored.names) | set(_path_partitions(f, root))
        missing = [c for c in schema.column_names if c not in have]
        if missing:
            raise SchemaError(f"{f}: staged part of table {schema.name!r} is missing column(s) {missing}")


def _key_groups(f: Path, root: Path, columns: tuple[str, ...]):
    """(distinct key tuples, label of each row into them) of part ``f``; None when it lacks a key column.

    Vectorised (factorize per column, codes re-densified after each): millions of rows in a fraction of a second.
    """
    import numpy as np
    import pandas as pd
    import pyarrow as pa

    parts = _path_partitions(f, root)
    inner = [c for c in columns if c not in parts]
    pf = parquet_file(f, read_dictionary=inner)   # ids are dictionary-encoded: read codes, not strings
    n = pf.metadata.num_rows
    codes = np.zeros(n, np.int64)
    t = None
    if inner:
        if any(c not in set(pf.schema_arrow.names) for c in inner):
            return None
        t = _read_pf(pf, f, columns=inner).unify_dictionaries()   # one dictionary per column across row groups
        for c in inner:
            col = t.column(c)
            if pa.types.is_dictionary(col.type):
                col = col.combine_chunks()
                k = np.asarray(col.indices.fill_null(-1), dtype=np.int64)
                u = col.dictionary
                k = np.where(k < 0, len(u), k)
            else:
                k, u = pd.factorize(col.to_pandas(), use_na_sentinel=False)
            codes, _ = pd.factorize(codes * (len(u) + 1) + k)
            codes = codes.astype(np.int64)
    labels, uniq_codes = pd.factorize(codes)
    first = np.empty(len(uniq_codes), np.int64)
    first[labels[::-1]] = np.arange(n)[::-1]
    firsts = {c: t.column(c).take(pa.array(first)).cast(pa.string()).to_pylist()
              if pa.types.is_dictionary(t.column(c).type) else t.column(c).take(pa.array(first)).to_pylist()
              for c in inner} if t is not None else {}
    uniq = [tuple(parts[c] if c in parts else (None if firsts[c][i] is None else str(firsts[c][i])) for c in columns)
            for i in range(len(first))]
    return uniq, labels


def merge_extra(old: dict[str, Any], new: dict[str, Any], present_trials: set[str] | None,
                summarise: Callable[[list[dict]], dict] | None = None) -> dict[str, Any]:
    """The extra metadata of a merged table (old rows kept + new rows), describing the whole table.

    The rule: per-recording facts live in ``recordings``, a list of records each with its ``trial``.  The
    merged list holds the new run's records and the old records of the trials still in the table
    (``present_trials``; None: keyed by something else than trials, so the new run's list is kept), sorted
    by trial.  ``summarise(records)`` rebuilds the table-level fields from them (``glove_layouts``, the
    ``estimated`` joints per trial …); any other field is the new run's.
    """
    if "recordings" not in old and "recordings" not in new:
        return dict(new)
    recs: dict[str, dict] = {}
    if present_trials is not None:
        recs = {str(r.get("trial")): r for r in old.get("recordings") or [] if str(r.get("trial")) in present_trials}
    recs.update({str(r.get("trial")): r for r in new.get("recordings") or []})
    merged = {**new, "recordings": [recs[t] for t in sorted(recs)]}
    if summarise is not None:
        merged.update(summarise(merged["recordings"]))
    return merged


def _extra_of(path: Path) -> dict[str, Any]:
    try:
        meta = _stored_schema(path).metadata or {}
    except HandpipeError:
        return {}
    return json.loads(meta[b"handpipe.extra"]) if b"handpipe.extra" in meta else {}


def merge_into(staged_root: Path, old_root: Path, schema: TableSchema, columns: tuple[str, ...],
               keys: set[tuple[str, ...]], run_id: str, entry: Any, old_hashes: dict[str, str],
               summarise: Callable[[list[dict]], dict] | None = None) -> dict[str, int]:
    """Incremental write: add to the staged table the rows of the old one whose key is not in ``keys``.

    Old part files with no replaced row are hard-linked (their recorded hashes reused), files with some
    replaced rows are rewritten without them.  The table's extra metadata is merged by ``merge_extra``
    (written to ``_common_metadata``, or the file's footer), so it describes the whole table, not the
    last run.  Returns counts of keys added / replaced / kept.
    """
    import numpy as np
    import pyarrow as pa

    keys = {tuple(str(x) for x in k) for k in keys}
    old_extra, new_extra = _extra_of(Path(old_root)), _extra_of(staged_root)   # before old parts join the staged ones
    new_keys: set[tuple[str, ...]] = set()
    for f in data_files(staged_root):
        g = _key_groups(f, staged_root, columns)
        if g is not None:
            new_keys |= set(g[0])
    old_keys: set[tuple[str, ...]] = set()

    def dropped(g) -> np.ndarray:
        uniq, labels = g
        return np.array([k in keys for k in uniq], dtype=bool)[labels] if len(labels) else np.zeros(0, dtype=bool)

    if staged_root.suffix == ".parquet" or Path(old_root).is_file():
        old = _read_whole(old_root)
        g = _key_groups(old_root, old_root, columns)
        if g is not None:
            old_keys = set(g[0])
        keep = ~dropped(g) if g is not None else np.ones(old.num_rows, dtype=bool)
        if keep.any():
            new = _read_whole(staged_root)
            kept = old.filter(pa.array(keep))
            both = pa.concat_tables([kept.replace_schema_metadata(new.schema.metadata), new], promote_options="permissive")
            tmp = staged_root.with_name(f".{staged_root.name}.merge-{uuid.uuid4().hex[:6]}")
            _write_parquet(both.replace_schema_metadata(new.schema.metadata), tmp)
            os.replace(tmp, staged_root)
    else:
        staged_root.mkdir(parents=True, exist_ok=True)
        taken = {f.relative_to(staged_root).as_posix() for f in data_files(staged_root)}
        # new part names that an old kept file also uses get the run id (old names stay: their hashes are reused)
        for f in data_files(old_root):
            rel = f.relative_to(old_root).as_posix()
            g = _key_groups(f, old_root, columns)
            drop = dropped(g) if g is not None else np.zeros(0, dtype=bool)
            if g is not None:
                old_keys |= set(g[0])
            if len(drop) and drop.all():
                continue
            dst = staged_root / rel
            if rel in taken:
                new_name = dst.with_name(f"{dst.stem}-{run_id}{dst.suffix}")
                os.replace(dst, new_name)
            dst.parent.mkdir(parents=True, exist_ok=True)
            if len(drop) and drop.any():
                t = _read_whole(f, partitioning=None)
                _write_parquet(t.filter(pa.array(~drop)), dst)
            else:
                try:
                    os.link(f, dst)
                except OSError:
                    shutil.copy2(f, dst)
                if rel in old_hashes:
                    entry.files[rel] = old_hashes[rel]
    old_keys.discard(())
    _merge_metadata(staged_root, columns, new_keys | (old_keys - keys), old_extra, new_extra, summarise)
    return {"added": len(new_keys - old_keys), "replaced": len(old_keys & keys), "kept": len(old_keys - keys)}


def _merge_metadata(staged_root: Path, columns: tuple[str, ...], present: set[tuple[str, ...]],
                    old_extra: dict[str, Any], new_extra: dict[str, Any], summarise) -> None:
    import pyarrow.parquet as pq

    if not old_extra and not new_extra:
        return
    trials = {k[columns.index("trial")] for k in present} if "trial" in columns else None
    merged = merge_extra(old_extra, new_extra, trials, summarise)
    if merged == new_extra:
        return
    aschema = _stored_schema(staged_root)
    aschema = aschema.with_metadata({**(aschema.metadata or {}), b"handpipe.extra": json.dumps(merged, default=str).encode()})
    if staged_root.is_file():
        t = pq.read_table(staged_root)
        tmp = staged_root.with_name(f".{staged_root.name}.merge-{uuid.uuid4().hex[:6]}")
        _write_parquet(t.replace_schema_metadata(aschema.metadata), tmp)
        os.replace(tmp, staged_root)
    else:
        tmp = _tmp_sibling(staged_root / COMMON_METADATA)
        pq.write_metadata(aschema, tmp)
        os.replace(tmp, staged_root / COMMON_METADATA)


COMMON_METADATA = "_common_metadata"


def remove_stray_temps(root: Path | str) -> int:
    """Delete the temp files a killed task left under ``root`` (its retry wrote the part itself)."""
    n = 0
    for f in Path(root).rglob(".*.tmp-*"):
        f.unlink(missing_ok=True)
        n += 1
    return n


def write_common_metadata(root: Path | str, schema: TableSchema | str, columns: list[str],
                          extra_metadata: dict[str, Any] | None = None) -> None:
    """``root/_common_metadata``: the table's Arrow schema and metadata (as a part's footer, plus the
    ``extra_metadata`` of the whole table) for a table whose parts were written one by one.  Parquet
    readers skip files starting with ``_``; ``table_metadata`` reads it first."""
    import pyarrow.parquet as pq

    root = Path(root)
    if isinstance(schema, str):
        schema = load_table_schema(schema)
    aschema = schema.arrow_schema(columns)
    if extra_metadata:
        aschema = aschema.with_metadata({**aschema.metadata, b"handpipe.extra": json.dumps(extra_metadata, default=str).encode()})
    part = [c for c in schema.partition_by if c in aschema.names]
    for c in part:
        aschema = aschema.remove(aschema.get_field_index(c))
    tmp = _tmp_sibling(root / COMMON_METADATA)
    pq.write_metadata(aschema, tmp)
    os.replace(tmp, root / COMMON_METADATA)


_SAMPLE_ROWS = 8192


def _compresses(col: pa.ChunkedArray) -> bool:
    """Whether a float column is worth Snappy after byte-stream-split: its first ``_SAMPLE_ROWS`` values,
    split and compressed, come to under 80 % (~25 µs a column). The choice depends on the part's values only,
    so a part's bytes do not depend on what ran it."""
    import numpy as np
    import pyarrow as pa

    if not col.num_chunks or col.null_count:
        return True
    first = col.chunk(0)
    n = min(len(first), _SAMPLE_ROWS)
    if not n:
        return True
    # straight from the Arrow buffer: Array.to_numpy imports pandas (0.2 s in a worker that has no other use for it)
    dtype = np.dtype(first.type.to_pandas_dtype())
    a = np.frombuffer(first.buffers()[1], dtype=dtype, count=n, offset=first.offset * dtype.itemsize)
    split = np.ascontiguousarray(a.view(np.uint8).reshape(len(a), a.itemsize).T)
    return len(pa.compress(split, codec="snappy", asbytes=True)) < 0.8 * split.nbytes


def _write_parquet(table: pa.Table, path: Path | Any, byte_stream_split: bool = False, part: bool = False) -> None:
    # dictionary-encode only the string columns: trying it on float joint angles costs
    # several times the whole write and never pays off
    import pyarrow as pa
    import pyarrow.parquet as pq

    dict_cols = [f.name for f in table.schema if pa.types.is_string(f.type)]
    floats = [f.name for f in table.schema if pa.types.is_floating(f.type)]
    if part:
        # parts of frame tables (the partition tasks' hot path). A float column that compresses (time stamps,
        # constant or quantised values) is byte-stream-split, then Snappy (encoding a 125 k-frame chunk's two glove
        # tables: Snappy 57 ms, LZ4 69 ms, zstd-1 108 ms). One that does not (joint angles at full precision, or
        # GraspDB's 5 decimals: Snappy saved 13 %) is written plain and uncompressed: its chunk of 1 M-frame
        # ingest glove encodes + digests in 41 instead of 59 ms for 22 % more bytes. Min/max statistics only where
        # a reader filters (ids, frame, t), not on the value columns (a third of an uncompressed write).
        # Integer columns (frame numbers: steps of 1) delta-encoded: a few bytes instead of ~0.5 MB per 125 k rows
        # after Snappy. Every Parquet reader (pyarrow, DuckDB, Polars) decodes it.
        stats = [f.name for f in table.schema if f.name not in floats or f.name == "t"]
        enc = {f.name: "DELTA_BINARY_PACKED" for f in table.schema if pa.types.is_integer(f.type) and f.name not in dict_cols}
        packed = [c for c in floats if _compresses(table.column(c))]
        enc.update({c: "BYTE_STREAM_SPLIT" for c in packed})
        enc.update({c: "PLAIN" for c in floats if c not in enc})
        comp = {f.name: "snappy" for f in table.schema}
        comp.update({c: "none" for c in floats if c not in packed})
        pq.write_table(table, path, compression=comp, use_dictionary=dict_cols or False, column_encoding=enc or None,
                       write_statistics=stats or False)
        return
    # float columns byte-stream-split before zstd (2.5x faster to write than zstd alone on joint angles,
    # files ~15 % larger)
    bss = floats if byte_stream_split else False
    pq.write_table(table, path, compression="zstd", use_dictionary=dict_cols or False, use_byte_stream_split=bss or False)


def _write_partitioned(table: pa.Table, root: Path, part: list[str], name: str) -> None:
    """Hive layout ``root/k1=v1/k2=v2/part-0.parquet``, partition columns kept in the paths only.

    One ``pq.write_table`` per partition (contiguous slices are zero-copy);
    several times faster than ``pyarrow.dataset.write_dataset`` on frame tables.
    """
    from concurrent.futures import ThreadPoolExecutor
    from urllib.parse import quote

    import pandas as pd
    import pyarrow as pa

    for c in part:
        if table.column(c).null_count:
            raise SchemaError(f"table {name!r}: partition column {c!r} has nulls")
    keys = pd.DataFrame({c: table.column(c).to_numpy(zero_copy_only=False) for c in part})
    groups = keys.groupby(part, sort=True).indices
    body = table.drop_columns(part)

    def write(item) -> None:
        key, idx = item
        key = key if isinstance(key, tuple) else (key,)
        sub = root.joinpath(*(f"{c}={quote(str(v), safe='')}" for c, v in zip(part, key)))
        sub.mkdir(parents=True, exist_ok=True)
        contiguous = idx[-1] - idx[0] + 1 == len(idx)
        piece = body.slice(int(idx[0]), len(idx)) if contiguous else body.take(pa.array(idx))
        _write_parquet(piece, sub / "part-0.parquet")

    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as ex:
        list(ex.map(write, groups.items()))


def _stored_schema(path: Path) -> pa.Schema:

    if path.is_file():
        return read_schema(path)
    if (path / COMMON_METADATA).is_file():   # a table written in parts: its schema and whole-table metadata
        return read_schema(path / COMMON_METADATA)
    files = data_files(path)
    if not files:
        raise HandpipeError(f"{path}: expected Parquet files in the table directory, found none")
    return read_schema(files[0])


def table_exists(path: Path | str) -> bool:
    path = pinned_path(path)
    return path.is_file() or (path.is_dir() and bool(data_files(path)))


def read_table(path: Path | str, schema: TableSchema | str | None = None, columns: list[str] | None = None,
               filters: list | None = None) -> pd.DataFrame:
    """Read a handpipe table; validates it against its stored (or the given) schema.

    A table of a dataset is read from the snapshot this process pinned (never half of a newer commit).
    """
    import pyarrow.parquet as pq

    path = pinned_path(path)
    if not table_exists(path):
        raise HandpipeError(f"{path}: table not found (expected a .parquet file or a directory of Parquet files)")
    stored = _stored_schema(path)
    if isinstance(schema, str):
        schema = load_table_schema(schema)
    found = schema_from_arrow(stored)
    if schema is None:
        schema = found
    elif found is not None and found.name != schema.name:
        raise SchemaError(f"{path}: expected table {schema.name!r}, found table {found.name!r}")
    if path.is_file():
        df = _read_whole(path, columns=columns, filters=filters).to_pandas()
    else:
        ds = _table_dataset(path, schema)
        flt = pq.filters_to_expression(filters) if filters else None
        try:
            t = ds.to_table(columns=columns, filter=flt)
        except _arrow_errors() as e:   # a part whose footer reads but whose pages do not decode
            raise _dataset_error(path, ds, e) from None
        df = t.to_pandas()
    return _conformed(df, schema, path, columns is None)


def _table_dataset(path: Path, schema: TableSchema | None):
    """A ``pyarrow.dataset`` of a table: its ``data_files`` (every one's footer read first, so a truncated or corrupt
    part is one line naming it, never silently left out), hive partition columns as strings, the union of the parts'
    columns."""
    import pyarrow as pa
    import pyarrow.dataset as pads

    if path.is_file():
        read_schema(path)
        return pads.dataset([str(path)], format="parquet")
    part = [c for c in (schema.partition_by if schema else ()) ]
    partitioning = pads.partitioning(pa.schema([(c, pa.string()) for c in part]), flavor="hive") if part else None
    files = [str(f) for f in data_files(path)]
    # parts written by different runs (incremental ingest) may have different extra columns (an 18- and a
    # 22-sensor glove): read them with the union of the columns, not the first file's
    stored = [read_schema(f) for f in files]
    schemas = {s.remove_metadata() for s in stored}
    unified = pa.unify_schemas(list(schemas), promote_options="permissive") if len(schemas) > 1 else None
    if unified is not None:
        for c in part:
            if c not in unified.names:
                unified = unified.append(pa.field(c, pa.string()))
        unified = unified.with_metadata(stored[0].metadata)
    return pads.dataset(files, format="parquet", partitioning=partitioning, partition_base_dir=str(path), schema=unified)


def _dataset_batches(path: Path, ds, **kw: Any) -> Iterator[pa.RecordBatch]:
    yield from _guarded_batches(ds.to_batches(**kw), lambda e: _dataset_error(path, ds, e))


def _dataset_error(path: Path, ds, e: BaseException) -> InputError:
    """A dataset read that failed: the file named in pyarrow's message if it names one, else the table."""
    msg = " ".join(str(e).split())
    for f in ds.files:
        if f in msg:
            return unreadable_parquet(f, e)
    return unreadable_parquet(path, e)


def _conformed(df: pd.DataFrame, schema: TableSchema | None, path: Path, whole: bool) -> pd.DataFrame:
    import pandas as pd

    if schema is not None and not path.is_file():
        # restore the schema's column order (partition columns come last from the dataset)
        order = [c for c in schema.column_names if c in df.columns] + [c for c in df.columns if c not in schema.column_names]
        df = df[order]
    if schema is not None:
        for c in df.columns:
            if isinstance(df[c].dtype, pd.CategoricalDtype):
                df[c] = df[c].astype(object)
        if whole:
            schema.validate(df, source=str(path))
            df = schema.conform(df)
    return df


def arrow_conformed(table: pa.Table, schema: TableSchema | None, path: Path) -> pa.Table:
    """``_conformed`` for a pyarrow Table (the pieces of ``fit retarget``: no pandas): columns in schema order (extras
    after), dictionary columns as their values, each column cast to its declared type where that loses nothing; a
    missing column, a type that does not fit or nulls in a non-nullable column are a SchemaError naming the file."""
    import pyarrow as pa

    from handpipe.schemas.arrays import cast, compute

    if schema is None:
        return table
    names = table.column_names
    order = [c for c in schema.column_names if c in names] + [c for c in names if c not in schema.column_names]
    arrays, fields = [], []
    for c in order:
        col = table.column(c)
        if pa.types.is_dictionary(col.type):
            col = cast(col, col.type.value_type)
        want = arrow_type(schema.column(c).dtype) if (c in schema.column_names or schema.extra_columns is not None) else None
        if want is not None and col.type != want and col.null_count != len(col):
            fits = ((pa.types.is_integer(want) and (pa.types.is_integer(col.type) or pa.types.is_floating(col.type)))
                    or (pa.types.is_floating(want) and (pa.types.is_integer(col.type) or pa.types.is_floating(col.type)))
                    or (pa.types.is_string(want) and pa.types.is_large_string(col.type)))
            try:
                if not fits:
                    raise pa.ArrowInvalid("")
                if pa.types.is_floating(col.type) and pa.types.is_integer(want):   # nullable ints stored as floats
                    col = compute("if_else", compute("is_nan", col), pa.scalar(None, col.type), col)
                col = cast(col, want)
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
                raise SchemaError(f"{path}: table {schema.name!r} column {c!r}: expected {schema.column(c).dtype}, "
                                  f"found {table.column(c).type}") from None
        elif want is not None and col.null_count == len(col) and col.type != want:
            col = pa.nulls(len(col), want)
        arrays.append(col)
        fields.append(pa.field(c, col.type))
    for c in schema.columns:
        if c.name not in names:
            raise SchemaError(f"{path}: table {schema.name!r} is missing column {c.name!r} ({c.dtype}, unit {c.unit})")
        if not c.nullable and table.column(c.name).null_count:
            raise SchemaError(f"{path}: table {schema.name!r} column {c.name!r}: {table.column(c.name).null_count} null "
                              "values in a non-nullable column")
    extras = [c for c in names if c not in schema.column_names]
    if extras and schema.extra_columns is None:
        raise SchemaError(f"{path}: table {schema.name!r} has unexpected column(s) {extras}; schema {schema.version} "
                          f"allows only {schema.column_names}")
    return pa.Table.from_arrays(arrays, schema=pa.schema(fields))


def read_table_decimated(path: Path | str, max_rows: int, filters: list | None = None) -> tuple[pd.DataFrame, int, int]:
    """(every ``stride``-th row of a table, rows in all, ``stride``): at most ``max_rows`` rows, streamed.

    The rows (after ``filters``) are counted first, then read in batches in the table's row order, keeping
    rows 0, stride, 2·stride, … of the whole: memory holds one batch plus the rows kept, never the table.
    ``max_rows`` <= 0, or a table that small: the whole table (``read_table``), stride 1."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.dataset as pads
    import pyarrow.parquet as pq

    path = pinned_path(path)
    if not table_exists(path):
        raise HandpipeError(f"{path}: table not found (expected a .parquet file or a directory of Parquet files)")
    schema = schema_from_arrow(_stored_schema(path))
    ds = _table_dataset(path, schema)
    flt = pq.filters_to_expression(filters) if filters else None
    try:
        n = ds.count_rows(filter=flt)
    except _arrow_errors() as e:
        raise _dataset_error(path, ds, e) from None
    if max_rows <= 0 or n <= max_rows:
        return read_table(path, filters=filters), n, 1
    stride = -(-n // max_rows)
    kept, pos = [], 0
    opts = pads.ParquetFragmentScanOptions(pre_buffer=False, buffer_size=1 << 20)
    for b in _dataset_batches(path, ds, filter=flt, batch_size=1 << 16, use_threads=False, fragment_scan_options=opts):
        idx = np.arange((-pos) % stride, b.num_rows, stride)
        if len(idx):
            kept.append(b.take(pa.array(idx)))
        pos += b.num_rows
    t = pa.Table.from_batches(kept, schema=ds.schema) if kept else ds.schema.empty_table()
    return _conformed(t.to_pandas(), schema, path, True), n, stride


def table_files(path: Path | str) -> list[Path]:
    """The Parquet files of a table (the file itself, or the directory's files in path order, hidden ones left out)."""
    p = Path(path)
    if p.is_file():
        return [p]
    return sorted(f for f in p.rglob("*.parquet") if not any(part.startswith((".", "_")) for part in f.relative_to(p).parts))


def partition_keys(path: Path | str, files: list[Path] | None = None) -> list[str]:
    """Hive partition columns of a table directory (``k=v`` folders of its first file), in folder order."""
    p = Path(path)
    files = table_files(p) if files is None else files
    if p.is_file() or not files:
        return []
    return [part.split("=", 1)[0] for part in files[0].relative_to(p).parts[:-1] if "=" in part]


def _file_batches(f: Path, root: Path, keys: list[str], columns: list[str], batch_rows: int) -> Iterator[pa.RecordBatch]:
    """One Parquet file's batches (the ``columns`` it has, in that order), its hive partition values (``k=v``
    folders under ``root``, as pyarrow.dataset decodes them) added as string columns.

    Read with ``pq.ParquetFile`` rather than ``pyarrow.dataset``: importing the latter makes pyarrow import pandas
    (0.2-0.4 s of a ``fit retarget`` that needs none); no pre-buffering, 1 MiB reads, so memory stays at one batch."""
    import pyarrow as pa

    from handpipe.schemas import arrays

    pf = parquet_file(f, pre_buffer=False, buffer_size=1 << 20)
    names = pf.schema_arrow.names
    parts = {k: v for k, v in _path_partitions(f, root).items() if k in keys and k not in names} if keys else {}
    have = [c for c in columns if c in names or c in parts]
    stored = [c for c in have if c in names]
    # (no stored column asked for: batches of no columns that still count the file's rows, as a dataset scan's)
    for b in iter_parquet_batches(pf, f, batch_size=batch_rows, columns=stored, use_threads=False):
        if any(c in parts for c in have):
            cols = [b.column(c) if c in names else arrays.const_string(parts[c], b.num_rows) for c in have]
            b = pa.RecordBatch.from_arrays(cols, names=have)
        elif b.schema.names != have:
            b = b.select(have)
        yield b


def scan_batches(path: Path | str, columns: list[str], batch_rows: int,
                 files: list[Path] | None = None) -> Iterator[pa.RecordBatch]:
    """A table's rows in a fixed order (file by file, in path order), in batches of at most ``batch_rows``.

    Hive partition columns come back as strings; memory stays at one batch rather than one row group.
    Columns a file does not have are left out of its batches.
    """
    p = Path(path)
    files = table_files(p) if files is None else files
    keys = partition_keys(p, files)
    for f in files:
        yield from _file_batches(Path(f), p, keys, columns, batch_rows)


class RowReader:
    """Rows ``[a, b)`` of the Parquet files of a table, read in batches as ``scan_batches`` reads them (hive partition
    columns as strings): one open scan (of the file read last) that later reads continue, so reading
    a file's rows piece after piece in order reads it once; memory holds one batch plus the rows asked for."""

    def __init__(self, root: Path | str, files: list[Path], columns: list[str], batch_rows: int = 1 << 16):
        self.root, self.files, self.columns, self.batch_rows = Path(root), files, columns, batch_rows
        self.keys = partition_keys(self.root, files)
        self._scan: dict[int, list] = {}   # file -> [batch iterator, current batch, its first row]

    def _open(self, fi: int) -> list:
        return [_file_batches(Path(self.files[fi]), self.root, self.keys, self.columns, self.batch_rows), None, 0]

    def read(self, fi: int, a: int, b: int) -> pa.Table:
        import pyarrow as pa

        st = self._scan.get(fi)
        if st is None or a < st[2]:   # rows before the current batch: scan the file again
            self._scan.clear()        # one open scan at a time (each holds its batch and read buffers)
            st = self._scan[fi] = self._open(fi)
        parts = []
        while True:
            it, cur, first = st
            if cur is None or first + cur.num_rows <= a:
                if cur is not None:
                    st[2] = first + cur.num_rows
                nxt = next(it, None)
                if nxt is None:
                    raise HandpipeError(f"{self.files[fi]}: expected rows {a} to {b}, found {st[2]} rows (changed while read?)")
                st[1] = nxt
                continue
            lo, hi = max(a, first) - first, min(b, first + cur.num_rows) - first
            if hi > lo:
                parts.append(cur.slice(lo, hi - lo))
            if first + cur.num_rows >= b:
                break
            st[2], st[1] = first + cur.num_rows, None
        return pa.Table.from_batches(parts) if parts else None

    def close(self) -> None:
        self._scan.clear()


CSV_BATCH_ROWS = 1 << 16


def csv_to_parquet(src: Path | str, dest: Path | str, *, strings: Sequence[str] = (), floats: Callable[[str], bool] = lambda c: False,
                   batch_rows: int | None = None) -> int:
    """A CSV table as one Parquet file at ``dest``, read and written ``batch_rows`` rows at a time (memory: one batch,
    whatever the file's size).  Column types: ``strings`` always text, columns where ``floats(name)`` float64, the
    others as pandas infers them from the first batch; later batches are cast to those types.  A parse error or a
    value that does not fit its column's type is an InputError naming the file and the lines.  Returns the rows."""
    import numpy as np
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    src, dest = Path(src), Path(dest)
    batch_rows = batch_rows or CSV_BATCH_ROWS

    def parse_error(e: Exception) -> InputError:
        return InputError(f"{src}: expected a CSV table, found a parse error: {' '.join(str(e).split())}")
    try:
        head = list(pd.read_csv(src, nrows=0).columns)
    except Exception as e:  # noqa: BLE001 - pandas raises several parser error types
        raise parse_error(e) from e
    _check_csv_fields(src, head)
    dtype = {c: str for c in head if c in strings}
    dest.parent.mkdir(parents=True, exist_ok=True)
    schema = None
    writer = None
    n = 0
    try:
        for chunk in pd.read_csv(src, chunksize=batch_rows, dtype=dtype):
            t = pa.Table.from_pandas(chunk, preserve_index=False)
            if schema is None:
                schema = pa.schema([pa.field(f.name, pa.float64() if floats(f.name) and f.name not in strings else
                                             pa.string() if pa.types.is_large_string(f.type) or f.name in strings
                                             else f.type) for f in t.schema])
                writer = pq.ParquetWriter(dest, schema, compression="zstd")
            cols = []
            for f in schema:
                try:
                    cols.append(t.column(f.name).cast(f.type))
                except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as e:
                    col = chunk[f.name]
                    where = f"{n + 2}-{n + 1 + t.num_rows}"    # lines (the header is line 1)
                    found = f"values that do not convert ({' '.join(str(e).split())[:120]})"
                    if pa.types.is_integer(f.type) or pa.types.is_floating(f.type):
                        bad = np.flatnonzero(pd.to_numeric(col, errors="coerce").isna().to_numpy() & col.notna().to_numpy())
                        if bad.size:
                            where, found = str(n + 2 + int(bad[0])), f"{str(col.iloc[int(bad[0])])[:40]!r}"
                    raise InputError(f"{src}:{where}: expected a number in column {f.name!r} ({f.type}"
                                     + ("" if floats(f.name) else f", as in the first {batch_rows} rows") + f"), found {found}"
                                     if pa.types.is_integer(f.type) or pa.types.is_floating(f.type) else
                                     f"{src}:{where}: expected column {f.name!r} as in the first {batch_rows} rows ({f.type}), "
                                     f"found {found}") from None
            writer.write_table(pa.Table.from_arrays(cols, schema=schema))
            n += t.num_rows
    except InputError:
        raise
    except (ValueError, TypeError, pd.errors.ParserError) as e:   # pyarrow's ArrowTypeError is a TypeError
        raise parse_error(e) from e
    finally:
        if writer is not None:
            writer.close()
    if writer is None:   # a header without rows
        pq.write_table(pa.Table.from_pandas(pd.DataFrame({c: pd.Series([], dtype=object if c in strings else float)
                                                          for c in head}), preserve_index=False), dest)
    return n


def _check_csv_fields(src: Path, head: list[str]) -> None:
    """Every line of a CSV file has the header's number of fields: a line cut short (pandas fills it with NaN) or
    with extra fields is an InputError naming the line.  One pass of pyarrow's CSV parser over the first column
    (single-threaded: it then knows the lines' numbers), streamed: memory holds one block."""
    import pyarrow as pa
    import pyarrow.csv as pcsv

    if not head:
        return
    bad: list = []

    def invalid(row):
        if not bad:
            bad.append(row)
        return "skip"
    try:
        r = pcsv.open_csv(src, read_options=pcsv.ReadOptions(use_threads=False, block_size=1 << 22),
                          parse_options=pcsv.ParseOptions(invalid_row_handler=invalid),
                          convert_options=pcsv.ConvertOptions(include_columns=[head[0]],
                                                              column_types={head[0]: pa.string()}))
        for _ in r:
            if bad:
                break
    except (pa.ArrowInvalid, OSError):   # not parsable by pyarrow's rules: left to pandas' parser and its errors
        return
    if bad:
        row = bad[0]
        line = f":{row.number}" if row.number is not None else ""
        raise InputError(f"{src}{line}: expected {row.expected_columns} fields (as the header has), found "
                         f"{row.actual_columns} (a line cut short, or a stray delimiter; fix or remove the line)")


def write_parts_as_file(parts: list[Path], path: Path | str, schema: TableSchema | str,
                        extra_metadata: dict[str, Any] | None = None, remove: bool = True) -> int:
    """One Parquet table file at ``path`` from part files (``write_part``) in order, one row group each, written as
    ``write_table`` writes a ``.parquet`` table (zstd, the schema and ``extra_metadata`` in the footer); memory
    holds one part.  ``remove``: each part is deleted once copied.  Returns the row count."""
    import pyarrow.parquet as pq

    def tables() -> Iterator[pa.Table]:
        for p in parts:
            yield pq.ParquetFile(p).read()   # (pq.read_table goes through pyarrow.dataset, which imports pandas)
            if remove:
                Path(p).unlink()

    names = [f.name for f in pq.read_schema(parts[0])] if parts else None
    return write_blocks_as_file(tables(), path, schema, extra_metadata, names=names)


def write_blocks_as_file(blocks: Iterable[pa.Table | pd.DataFrame], path: Path | str, schema: TableSchema | str,
                         extra_metadata: dict[str, Any] | None = None, names: list[str] | None = None) -> int:
    """One Parquet table file at ``path`` from blocks of rows (Arrow tables or DataFrames, e.g. a stage's generator)
    in order, one row group each, as ``write_table`` writes a ``.parquet`` table (zstd, the schema and
    ``extra_metadata`` in the footer); memory holds one block.  ``names``: the column order (default: the first
    block's).  Not atomic: write into a staging area (``StageContext.table_root``).  Returns the row count."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from handpipe.schemas.arrays import cast

    if isinstance(schema, str):
        schema = load_table_schema(schema)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    w, aschema, n = None, None, 0
    try:
        for b in blocks:
            t = b if isinstance(b, pa.Table) else to_arrow(b, schema)   # (validated, the schema's types)
            if w is None:
                names = names or t.column_names
                aschema = _arrow_schema(schema, names, extra_metadata)
                dict_cols = [f.name for f in aschema if pa.types.is_string(f.type)]
                w = pq.ParquetWriter(path, aschema, compression="zstd", use_dictionary=dict_cols or False)
            part = arrow_part(t, schema).select(names)
            # column by column (Table.cast imports pyarrow.compute: 35-40 ms of a fresh process)
            w.write_table(pa.Table.from_arrays([c if c.type == f.type else cast(c, f.type)
                                                for c, f in zip(part.columns, aschema)], schema=aschema))
            n += t.num_rows
        if w is None:   # no blocks: the empty table
            aschema = _arrow_schema(schema, names or schema.column_names, extra_metadata)
            w = pq.ParquetWriter(path, aschema, compression="zstd")
    finally:
        if w is not None:
            w.close()
    return n


def table_metadata(path: Path | str) -> dict[str, Any]:
    """The handpipe schema dict and extra metadata stored with a table."""
    stored = _stored_schema(pinned_path(path))
    meta = stored.metadata or {}
    out: dict[str, Any] = {}
    if SCHEMA_METADATA_KEY in meta:
        out["schema"] = json.loads(meta[SCHEMA_METADATA_KEY])
    if b"handpipe.extra" in meta:
        out["extra"] = json.loads(meta[b"handpipe.extra"])
    return out


def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    """The sha256 of an input file, as ``sha256sum`` prints it (the manifest's input records)."""
    return _hash_file(hashlib.sha256(), path, chunk)


def _hash_file(h: Any, path: Path, chunk: int = 1 << 22) -> str:
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


# The digest of the files handpipe writes into a dataset (table parts, extra files): XXH3-128, ~10 GB/s on one
# core against sha256's 1.2 GB/s with SHA-NI, as ClickHouse checksums its parts with a 128-bit CityHash. These
# digests catch a damaged or swapped part and tell which table version a stage read; they are not a defence
# against someone who can rewrite the manifest too.  sha256 stays for input files (their records match
# sha256sum).  Digests carry their algorithm ("xxh3-128:<hex>"); a bare 64-digit hex digest is a sha256 of an
# older dataset, and is checked as one.
PART_DIGEST = "xxh3-128"


def part_digest_file(path: Path) -> str:
    """The digest of a file of a dataset's table: ``"xxh3-128:<hex>"``."""
    import xxhash

    return PART_DIGEST + ":" + _hash_file(xxhash.xxh3_128(), path)


def digest_like(path: Path, recorded: str | None) -> str:
    """``path``'s digest by the algorithm of ``recorded`` (a digest from a manifest): an older dataset's bare
    sha256 is recomputed as a sha256, anything else (or nothing recorded) as ``part_digest_file``."""
    if recorded is not None and ":" not in recorded:
        return sha256_file(path)
    return part_digest_file(path)


def file_record(path: Path) -> dict[str, Any]:
    # resolved: the fingerprint must not change with how the path was typed (relative, absolute, via a link)
    path = Path(path).resolve()
    return {"path": str(path), "size": path.stat().st_size, "sha256": sha256_file(path)}


def table_fingerprint(path: Path) -> str:
    """A content hash of a table (all its data files; the same hash the snapshot manifest records)."""
    from .snapshot import entry_hash, list_files

    path = pinned_path(Path(path))
    if path.is_file():
        return entry_hash({path.name: part_digest_file(path)})
    return entry_hash({rel: part_digest_file(path / rel) for rel in list_files(path)})


def pinned_path(path: Path | str) -> Path:
    """``path`` inside a dataset, resolved through the one snapshot this process reads (see pipeline/snapshot.py)."""
    from .snapshot import pinned_path as _pp

    return _pp(path)
