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
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from handpipe.schemas import SCHEMA_METADATA_KEY, SchemaError, TableSchema, load_table_schema, schema_from_arrow

from .errors import HandpipeError


def _tmp_sibling(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")


def replace_path(tmp: Path, final: Path) -> None:
    """Move ``tmp`` onto ``final`` (file or directory) with no moment where a half table is visible."""
    final.parent.mkdir(parents=True, exist_ok=True)
    if final.is_dir() and not final.is_symlink():
        trash = final.with_name(f".{final.name}.old-{uuid.uuid4().hex[:8]}")
        os.replace(final, trash)
        os.replace(tmp, final)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(tmp, final)


def write_json_atomic(path: Path, obj: Any) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_sibling(path)
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=False, default=str) + "\n")
    os.replace(tmp, path)


def to_arrow(df: pd.DataFrame, schema: TableSchema, extra_metadata: dict[str, Any] | None = None) -> pa.Table:
    """Validate and convert column by column (no intermediate DataFrame copy)."""
    schema.validate(df)
    names = schema.column_names + [c for c in df.columns if c not in schema.column_names]
    aschema = schema.arrow_schema(names)
    if extra_metadata:
        meta = dict(aschema.metadata)
        meta[b"handpipe.extra"] = json.dumps(extra_metadata, default=str).encode()
        aschema = aschema.with_metadata(meta)
    arrays = []
    for field in aschema:
        col = df[field.name]
        if isinstance(col.dtype, pd.CategoricalDtype):
            col = col.astype(object)
        if pa.types.is_integer(field.type) and pd.api.types.is_float_dtype(col):
            col = col.astype("Int64")  # integral floats (validated) with NaN → nullable ints
        arrays.append(pa.Array.from_pandas(col.to_numpy() if col.dtype.kind in "fiub" else col, type=field.type))
    return pa.Table.from_arrays(arrays, schema=aschema)


def write_table(path: Path | str, df: pd.DataFrame, schema: TableSchema | str,
                extra_metadata: dict[str, Any] | None = None, *, atomic: bool = True) -> int:
    """Write ``df`` as table ``schema`` at ``path``; returns the row count."""
    path = Path(path)
    if isinstance(schema, str):
        schema = load_table_schema(schema)
    table = to_arrow(df, schema, extra_metadata)
    target = _tmp_sibling(path) if atomic else path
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
        replace_path(target, path)
    return table.num_rows


def write_part(path: Path | str, df: pd.DataFrame, schema: TableSchema | str,
               extra_metadata: dict[str, Any] | None = None) -> int:
    """Write one part file of a partitioned table (schema and metadata in the footer as ``write_table``
    writes them; the schema's partition columns live in the hive directories of ``path``, not in the
    file).  Temp file + rename: a retried task rewrites the same part.  Returns the row count."""
    path = Path(path)
    if isinstance(schema, str):
        schema = load_table_schema(schema)
    table = to_arrow(df, schema, extra_metadata)
    part = [c for c in schema.partition_by if c in table.column_names]
    if part:
        table = table.drop_columns(part)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_sibling(path)
    try:
        _write_parquet(table, tmp, byte_stream_split=True)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return table.num_rows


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


def _write_parquet(table: pa.Table, path: Path, byte_stream_split: bool = False) -> None:
    # dictionary-encode only the string columns: trying it on float joint angles costs
    # several times the whole write and never pays off
    dict_cols = [f.name for f in table.schema if pa.types.is_string(f.type)]
    # parts of frame tables: float columns byte-stream-split before zstd (2.5x faster to write than zstd
    # alone on joint angles, files ~15 % larger); every Parquet reader (pyarrow, DuckDB, Polars) decodes it
    bss = [f.name for f in table.schema if pa.types.is_floating(f.type)] if byte_stream_split else False
    pq.write_table(table, path, compression="zstd", use_dictionary=dict_cols or False, use_byte_stream_split=bss or False)


def _write_partitioned(table: pa.Table, root: Path, part: list[str], name: str) -> None:
    """Hive layout ``root/k1=v1/k2=v2/part-0.parquet``, partition columns kept in the paths only.

    One ``pq.write_table`` per partition (contiguous slices are zero-copy);
    several times faster than ``pyarrow.dataset.write_dataset`` on frame tables.
    """
    from concurrent.futures import ThreadPoolExecutor
    from urllib.parse import quote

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
        return pq.read_schema(path)
    if (path / COMMON_METADATA).is_file():
        return pq.read_schema(path / COMMON_METADATA)
    files = sorted(path.rglob("*.parquet"))
    if not files:
        raise HandpipeError(f"{path}: expected Parquet files in the table directory, found none")
    return pq.read_schema(files[0])


def table_exists(path: Path | str) -> bool:
    path = Path(path)
    return path.is_file() or (path.is_dir() and any(path.rglob("*.parquet")))


def read_table(path: Path | str, schema: TableSchema | str | None = None, columns: list[str] | None = None,
               filters: list | None = None) -> pd.DataFrame:
    """Read a handpipe table; validates it against its stored (or the given) schema."""
    path = Path(path)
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
        df = pq.read_table(path, columns=columns, filters=filters).to_pandas()
    else:
        part = [c for c in (schema.partition_by if schema else ()) ]
        ds = pads.dataset(path, format="parquet",
                          partitioning=pads.partitioning(pa.schema([(c, pa.string()) for c in part]), flavor="hive") if part else None,
                          exclude_invalid_files=True)
        flt = pq.filters_to_expression(filters) if filters else None
        df = ds.to_table(columns=columns, filter=flt).to_pandas()
        # restore the schema's column order (partition columns come last from the dataset)
        if schema is not None:
            order = [c for c in schema.column_names if c in df.columns] + [c for c in df.columns if c not in schema.column_names]
            df = df[order]
    if schema is not None:
        for c in df.columns:
            if isinstance(df[c].dtype, pd.CategoricalDtype):
                df[c] = df[c].astype(object)
        if columns is None:
            schema.validate(df, source=str(path))
            df = schema.conform(df)
    return df


def table_metadata(path: Path | str) -> dict[str, Any]:
    """The handpipe schema dict and extra metadata stored with a table."""
    stored = _stored_schema(Path(path))
    meta = stored.metadata or {}
    out: dict[str, Any] = {}
    if SCHEMA_METADATA_KEY in meta:
        out["schema"] = json.loads(meta[SCHEMA_METADATA_KEY])
    if b"handpipe.extra" in meta:
        out["extra"] = json.loads(meta[b"handpipe.extra"])
    return out


def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def file_record(path: Path) -> dict[str, Any]:
    path = Path(path)
    return {"path": str(path), "size": path.stat().st_size, "sha256": sha256_file(path)}


def table_fingerprint(path: Path) -> str:
    """A content hash of a table (all its Parquet files)."""
    path = Path(path)
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(path.rglob("*.parquet"))
    for f in files:
        h.update(str(f.relative_to(path) if f != path else f.name).encode())
        h.update(sha256_file(f).encode())
    return h.hexdigest()
