"""Schemas as data: table schemas, hand models, glove layouts and marker configs.

Everything here is JSON/YAML shipped as package data; this module only loads
and validates it.  Table schemas are written into every Parquet file handpipe
writes (key ``handpipe.schema``) and checked again on read.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

# numpy/pandas/pyarrow are imported inside the functions that use them: the CLI imports this module to
# build its --help, and must start without them (see bench/bench_startup.py).
if TYPE_CHECKING:
    import pandas as pd
    import pyarrow as pa

from .errors import InputError, SchemaError

SCHEMA_METADATA_KEY = b"handpipe.schema"

DTYPES: tuple[str, ...] = ("string", "int64", "int32", "float64", "float32", "bool")


def arrow_type(dtype: str) -> "pa.DataType":
    """The Arrow type of a schema dtype name."""
    import pyarrow as pa

    return {"string": pa.string(), "int64": pa.int64(), "int32": pa.int32(), "float64": pa.float64(),
            "float32": pa.float32(), "bool": pa.bool_()}[dtype]

_PANDAS_DTYPES = {
    "string": "string",
    "int64": "Int64",
    "int32": "Int32",
    "float64": "float64",
    "float32": "float32",
    "bool": "boolean",
}


def resource_dir(kind: str) -> Path:
    """Folder of shipped data files of one kind (``tables``, ``hands``, ``gloves``, ``markers``)."""
    from importlib import resources  # zipfile & co.: only when a data file is read

    return Path(str(resources.files("handpipe.schemas").joinpath(kind)))


DATA_FILE_SUFFIXES = (".json", ".yaml", ".yml")


def shipped_names(kind: str) -> list[str]:
    """Names of the shipped data files of one kind (``schemas/<kind>/<name>.json``; not ``x.map.json``)."""
    return sorted(p.stem for p in resource_dir(kind).glob("*.json") if "." not in p.stem)


def read_data_file(path: str | Path, what: str, error: type[Exception] = InputError) -> Any:
    """The parsed content of a JSON or YAML file (YAML by suffix); errors name the file, the line and ``what``."""
    p = Path(path)
    if not p.is_file():
        raise error(f"{p}: expected a {what} file, found nothing there")
    text = p.read_text()
    if p.suffix.lower() in (".yaml", ".yml"):
        import yaml

        try:
            return yaml.safe_load(text)
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            loc = f"{p}:{mark.line + 1}" if mark is not None else f"{p}"
            raise error(f"{loc}: expected a YAML {what}, found invalid YAML ({getattr(e, 'problem', e)})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise error(f"{p}:{e.lineno}: expected a JSON {what}, found invalid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None


@dataclass(frozen=True)
class DataFile:
    """A data file loaded by ``load_data_file``: its content, where it was, and its shipped name (None for a user file)."""

    data: dict[str, Any]
    path: Path
    shipped: str | None = None


def load_data_file(kind: str, name_or_path: str | Path, what: str, error: type[Exception] = InputError) -> DataFile:
    """The one loader of shipped data: a shipped name (``schemas/<kind>/<name>.json``) or a JSON/YAML path.

    A value with a data-file suffix, or naming an existing file, is a path; anything else a shipped name.
    Errors (of type ``error``) list the shipped names.
    """
    s = str(name_or_path)
    p = Path(s)
    if p.suffix.lower() in DATA_FILE_SUFFIXES or p.is_file():
        shipped = None
    else:
        shipped, p = s, resource_dir(kind) / f"{s}.json"
        if not p.is_file():
            known = ", ".join(shipped_names(kind)) or "none"
            raise error(f"unknown {what} {s!r}: expected one of {known} or a path to a .json/.yaml file")
    d = read_data_file(p, what, error)
    if not isinstance(d, dict):
        raise error(f"{p}: expected a {what} (a JSON/YAML object), found {type(d).__name__}")
    return DataFile(d, p, shipped)


@dataclass(frozen=True)
class Column:
    name: str
    dtype: str
    unit: str | None = None
    nullable: bool = True
    description: str = ""

    def __post_init__(self) -> None:
        if self.dtype not in DTYPES:
            raise SchemaError(f"column {self.name!r}: dtype {self.dtype!r} not one of {sorted(DTYPES)}")


@dataclass(frozen=True)
class TableSchema:
    name: str
    version: str
    columns: tuple[Column, ...]
    description: str = ""
    partition_by: tuple[str, ...] = ()
    # dynamic columns (robot joint names, alpha_1..K, ...): dtype and unit
    extra_columns: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    # -- construction -----------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TableSchema":
        for key in ("name", "version", "columns"):
            if key not in d:
                raise SchemaError(f"table schema is missing field {key!r}")
        cols = []
        for i, c in enumerate(d["columns"]):
            if "name" not in c or "dtype" not in c:
                raise SchemaError(f"table schema {d['name']!r}: column #{i} needs 'name' and 'dtype'")
            cols.append(Column(c["name"], c["dtype"], c.get("unit"), c.get("nullable", True), c.get("description", "")))
        names = [c.name for c in cols]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise SchemaError(f"table schema {d['name']!r}: duplicate columns {sorted(dup)}")
        part = tuple(d.get("partition_by", ()))
        for p in part:
            if p not in names:
                raise SchemaError(f"table schema {d['name']!r}: partition column {p!r} is not a column")
        known = {"name", "version", "columns", "description", "partition_by", "extra_columns"}
        return cls(
            name=d["name"], version=str(d["version"]), columns=tuple(cols),
            description=d.get("description", ""), partition_by=part,
            extra_columns=d.get("extra_columns"),
            extra={k: v for k, v in d.items() if k not in known},
        )

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "name": self.name, "version": self.version, "description": self.description,
            "partition_by": list(self.partition_by),
            "columns": [c.__dict__.copy() for c in self.columns],
        }
        if self.extra_columns is not None:
            d["extra_columns"] = self.extra_columns
        d.update(self.extra)
        return d

    # -- queries ----------------------------------------------------------
    @property
    def column_names(self) -> list[str]:
        return [c.name for c in self.columns]

    def column(self, name: str) -> Column:
        for c in self.columns:
            if c.name == name:
                return c
        if self.extra_columns is not None:
            return Column(name, self.extra_columns.get("dtype", "float64"), self.extra_columns.get("unit"))
        raise KeyError(name)

    def units(self, df_columns: list[str] | None = None) -> dict[str, str | None]:
        names = df_columns if df_columns is not None else self.column_names
        return {n: self.column(n).unit for n in names}

    # -- validation -------------------------------------------------------
    def validate(self, df: "pd.DataFrame", source: str | None = None) -> None:
        """Raise SchemaError naming every missing column (with the columns found), else the first mistyped/null one."""
        where = f"{source}: " if source else ""
        cols = list(df.columns)
        missing = [c for c in self.columns if c.name not in cols]
        if len(missing) == 1:
            c = missing[0]
            raise SchemaError(f"{where}table {self.name!r} is missing column {c.name!r} ({c.dtype}, unit {c.unit})")
        if missing:
            raise SchemaError(f"{where}expected table {self.name!r} with columns {', '.join(self.column_names)}, found "
                              f"columns {', '.join(map(str, cols[:20])) or 'none'}: missing "
                              f"{', '.join(repr(c.name) for c in missing)}")
        for c in self.columns:
            s = df[c.name]
            if not _dtype_compatible(s, c.dtype):
                raise SchemaError(f"{where}table {self.name!r} column {c.name!r}: expected {c.dtype}, found {s.dtype}")
            if not c.nullable and s.isna().any():
                n = int(s.isna().sum())
                raise SchemaError(f"{where}table {self.name!r} column {c.name!r}: {n} null values in a non-nullable column")
        extras = [c for c in cols if c not in self.column_names]
        if extras and self.extra_columns is None:
            raise SchemaError(f"{where}table {self.name!r} has unexpected column(s) {extras}; schema {self.version} allows only {self.column_names}")
        if extras:
            want = self.extra_columns.get("dtype", "float64")
            for c in extras:
                if not _dtype_compatible(df[c], want):
                    raise SchemaError(f"{where}table {self.name!r} column {c!r}: expected {want}, found {df[c].dtype}")

    def conform(self, df: "pd.DataFrame") -> "pd.DataFrame":
        """Columns in schema order (extras after), cast to the declared dtypes."""
        self.validate(df)
        df = df.reset_index(drop=True)  # columns are rebuilt on a fresh 0..n-1 index
        out = {}
        for c in self.columns:
            out[c.name] = _cast(df[c.name], c.dtype)
        for c in df.columns:
            if c not in out:
                out[c] = _cast(df[c], self.extra_columns.get("dtype", "float64"))  # type: ignore[union-attr]
        import pandas as pd

        return pd.DataFrame(out, index=pd.RangeIndex(len(df)))

    def arrow_schema(self, df_columns: list[str]) -> "pa.Schema":
        import pyarrow as pa

        fields = [pa.field(n, arrow_type(self.column(n).dtype), nullable=True) for n in df_columns]
        meta = {SCHEMA_METADATA_KEY: json.dumps(self.metadata_for(df_columns)).encode()}
        return pa.schema(fields, metadata=meta)

    def metadata_for(self, df_columns: list[str]) -> dict[str, Any]:
        d = self.to_dict()
        d["units"] = self.units(df_columns)
        return d


def _dtype_compatible(s: "pd.Series", dtype: str) -> bool:
    import numpy as np
    import pandas as pd

    if s.isna().all():
        return True  # an all-null column fits any declared type
    if dtype == "string":
        return pd.api.types.is_string_dtype(s) or pd.api.types.is_object_dtype(s) or isinstance(s.dtype, pd.CategoricalDtype)
    if dtype in ("int64", "int32"):
        if pd.api.types.is_integer_dtype(s):
            return True
        if pd.api.types.is_float_dtype(s):  # nullable ints read back as float with NaN
            v = s.dropna().to_numpy()
            return bool(np.all(v == np.round(v)))
        return False
    if dtype in ("float64", "float32"):
        return pd.api.types.is_numeric_dtype(s) and not pd.api.types.is_bool_dtype(s)
    if dtype == "bool":
        return pd.api.types.is_bool_dtype(s) or (pd.api.types.is_object_dtype(s) and s.dropna().map(type).eq(bool).all())
    return False


def _cast(s: "pd.Series", dtype: str) -> "pd.Series":
    import pandas as pd

    if dtype == "string":
        if isinstance(s.dtype, pd.CategoricalDtype):
            s = s.astype(object)
        return s.astype("string")
    if dtype in ("float64", "float32"):
        return s.astype(dtype)
    if dtype in ("int64", "int32"):
        return s.astype(_PANDAS_DTYPES[dtype]) if s.isna().any() else s.astype(dtype)
    if dtype == "bool":
        return s.astype("boolean") if s.isna().any() else s.astype(bool)
    raise SchemaError(dtype)


_SCHEMA_CACHE: dict[str, TableSchema] = {}


def load_table_schema(name: str) -> TableSchema:
    """The shipped schema ``schemas/tables/<name>.json``."""
    if name not in _SCHEMA_CACHE:
        _SCHEMA_CACHE[name] = TableSchema.from_dict(load_data_file("tables", name, "table schema", SchemaError).data)
    return _SCHEMA_CACHE[name]


def list_table_schemas() -> list[str]:
    return sorted(p.stem for p in resource_dir("tables").glob("*.json"))


def schema_from_arrow(schema: "pa.Schema") -> TableSchema | None:
    meta = schema.metadata or {}
    raw = meta.get(SCHEMA_METADATA_KEY)
    if raw is None:
        return None
    d = json.loads(raw)
    d.pop("units", None)
    return TableSchema.from_dict(d)


# --- joint names of the 24-DoF human model (Cobos et al.) -------------------------
FINGERS = ("thumb", "index", "middle", "ring", "little")
HUMAN24_JOINTS: tuple[str, ...] = (
    "thumb_tmc_aa", "thumb_tmc_fe", "thumb_mcp_fe", "thumb_ip",
    *[f"{f}_{j}" for f in FINGERS[1:] for j in ("cmc", "mcp_aa", "mcp_fe", "pip", "dip")],
)
WRIST_JOINTS = ("wrist_fe", "wrist_aa")
# no joint of a hand (or a glove sensor) turns further than a full turn: an angle beyond it is not an angle in rad
# (a damaged value, or degrees read as rad); ingest quarantines such rows and the fits refuse them
MAX_ABS_ANGLE = 6.283185307179586   # 2π rad

# Grasp vocabulary (Cobos et al.): the five Cobos families, kept in one place.
GRASP_FAMILIES = (
    "prismatic_precision", "prismatic_power", "circular_power", "circular_precision", "heavy_power",
)

# Keypoint layouts and source formats (schemas/keypoints/*.json); imported last because it uses the loaders above.
from .keypoint_files import KeypointFormat, KeypointLayout, list_keypoint_formats, load_keypoint_format, load_keypoint_layout  # noqa: E402,F401
