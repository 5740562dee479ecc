"""Arrow arrays from numpy columns and back, built from their buffers.

pyarrow's own conversions (``pa.array``, ``pa.scalar``, ``Array.to_numpy``, ``np.asarray(array)``, ``take`` with a
list) go through its pandas shim, which imports pandas on first use: 0.2-0.4 s in a fresh process (a ``fit
retarget`` or a partition worker) that has no other use for pandas. These helpers cover the columns handpipe's
tables hold (floats, integers, booleans, strings, dictionary-encoded strings); anything else falls back to
pyarrow's own conversion.

The few Arrow compute functions the pieces of ``fit retarget`` use (``cast``, ``compute``) are called by name, without
importing ``pyarrow.compute``, and ``distinct`` stands in for ``np.unique`` there: each of those imports costs a fresh
process 35-40 ms and 15-20 ms (``pyarrow.compute`` wraps its ~290 functions with docstrings; ``np.unique`` imports
numpy.ma for its masked-array check), measured on this project's benchmark host.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Iterable

import numpy as np

if TYPE_CHECKING:
    import pyarrow as pa

# numpy dtype names that are also pyarrow type factories (pa.float64(), pa.int32(), ...)
_NUMERIC = frozenset({"float64", "float32", "int64", "int32", "int16", "int8", "uint64", "uint32", "uint16", "uint8"})


def from_numpy(a: np.ndarray, null: np.ndarray | None = None) -> pa.Array:
    """A 1-D numeric or boolean numpy column as an Arrow array (no copy when contiguous; NaN stays NaN), null where
    the boolean mask ``null`` is set."""
    import pyarrow as pa

    a = np.ascontiguousarray(a)
    n_null = int(null.sum()) if null is not None else 0
    valid = pa.py_buffer(np.packbits(~null, bitorder="little")) if n_null else None
    if a.dtype == bool:
        return pa.Array.from_buffers(pa.bool_(), len(a), [valid, pa.py_buffer(np.packbits(a, bitorder="little"))], null_count=n_null)
    if a.dtype.name not in _NUMERIC or a.dtype.byteorder == ">":
        raise TypeError(f"from_numpy: expected a numeric or boolean column in native byte order, found dtype {a.dtype}")
    return pa.Array.from_buffers(getattr(pa, a.dtype.name)(), len(a), [valid, pa.py_buffer(a)], null_count=n_null)


def nan_as_null(col: pa.Array | pa.ChunkedArray) -> pa.Array | pa.ChunkedArray:
    """A float column with its NaN as nulls (as pandas' missing values); any other column as it is."""
    import pyarrow as pa

    if not pa.types.is_floating(col.type) or pa.types.is_float16(col.type):
        return col
    v = to_numpy(col)
    nan = np.isnan(v)
    return from_numpy(v, nan) if nan.any() else col


def from_values(v, type: pa.DataType) -> pa.Array:
    """A numpy column (or sequence) as an Arrow array of ``type``, NaN and None as nulls: what ``pa.array(v, type,
    from_pandas=True)`` gives for the numeric, boolean and string columns of handpipe's tables."""
    import pyarrow as pa

    if pa.types.is_string(type) or pa.types.is_large_string(type):
        out = strings(v)
        return out if type == out.type else cast(out, type)
    v = np.asarray(v)
    if pa.types.is_boolean(type) and v.dtype == bool:
        return from_numpy(v)
    if (pa.types.is_integer(type) or (pa.types.is_floating(type) and not pa.types.is_float16(type))) and v.dtype.kind in "biufO":
        if v.dtype == object:
            null = np.fromiter((x is None or (isinstance(x, float) and x != x) for x in v), bool, len(v))
            f = np.array([0.0 if m else x for x, m in zip(v, null)], float)
        else:
            f = v
            null = np.isnan(v) if v.dtype.kind == "f" else np.zeros(len(v), bool)
        dtype = np.dtype(type.to_pandas_dtype())
        if dtype.kind in "iu" and f.dtype.kind == "f":
            ok = ~null
            if not np.array_equal(f[ok], np.round(f[ok])):
                raise TypeError(f"from_values: expected whole numbers for {type}, found fractional values")
            f = np.where(null, 0, f)
        return from_numpy(f.astype(dtype, copy=False), null if null.any() else None)
    return pa.array(v, type=type, from_pandas=True)


def strings(values: Iterable) -> pa.Array:
    """Python strings (None, or a float NaN: null) as an Arrow string array."""
    import pyarrow as pa

    enc = [None if v is None or (isinstance(v, float) and v != v) else str(v).encode() for v in values]
    lens = np.fromiter((0 if e is None else len(e) for e in enc), dtype=np.int64, count=len(enc))
    offsets = np.zeros(len(enc) + 1, dtype=np.int64)
    np.cumsum(lens, out=offsets[1:])
    valid = np.fromiter((e is not None for e in enc), dtype=bool, count=len(enc))
    bitmap = None if valid.all() else pa.py_buffer(np.packbits(valid, bitorder="little"))
    data = pa.py_buffer(b"".join(e or b"" for e in enc))
    if offsets[-1] < 2**31:
        return pa.Array.from_buffers(pa.string(), len(enc), [bitmap, pa.py_buffer(offsets.astype(np.int32)), data],
                                     null_count=int((~valid).sum()))
    return cast(pa.Array.from_buffers(pa.large_string(), len(enc), [bitmap, pa.py_buffer(offsets), data],
                                      null_count=int((~valid).sum())), pa.string())


def const_string(value: str | None, n: int) -> pa.Array:
    """A string column holding one value ``n`` times (or ``n`` nulls): no Python object per row."""
    import pyarrow as pa

    if value is None:
        return pa.nulls(n, pa.string())
    b = str(value).encode()
    if n * len(b) >= 2**31 - 1:   # past 32-bit string offsets (gigabytes of one label)
        return cast(pa.DictionaryArray.from_arrays(from_numpy(np.zeros(n, dtype=np.int32)), strings([value])), pa.string())
    offsets = np.arange(n + 1, dtype=np.int32) * np.int32(len(b))
    return pa.Array.from_buffers(pa.string(), n, [None, pa.py_buffer(offsets), pa.py_buffer(b * n)])


def _compute_module():
    """pyarrow's compute functions without its Python layer (``pyarrow._compute``, which ``pyarrow.compute`` wraps);
    ``pyarrow.compute`` itself where that module is not found."""
    try:
        from pyarrow import _compute as mod

        mod.call_function, mod.CastOptions, mod.SortOptions  # noqa: B018 (the names used below)
    except (ImportError, AttributeError):
        import pyarrow.compute as mod
    return mod


def compute(name: str, *args, options=None):
    """Arrow compute function ``name`` on ``args`` with its options object (``pyarrow.compute.call_function``):
    ``compute("is_null", col)``, ``compute("sort_indices", table, options=sort_options([...]))``."""
    return _compute_module().call_function(name, list(args), options)


def cast(col, type: pa.DataType):
    """``pyarrow.compute.cast(col, type)``: a safe cast (an error where values do not fit)."""
    return compute("cast", col, options=_compute_module().CastOptions.safe(type))


def sort_options(sort_keys):
    """``pyarrow.compute.SortOptions(sort_keys)``: (name, "ascending" | "descending", "at_start" | "at_end") keys."""
    return _compute_module().SortOptions(sort_keys)


def distinct(a) -> np.ndarray:
    """The sorted distinct values of a 1-D array: ``np.unique(a)`` for numbers and strings (numpy.ma not imported)."""
    a = np.sort(np.asarray(a).ravel())
    return a[np.r_[True, a[1:] != a[:-1]]] if a.size else a


def _valid(arr: pa.Array) -> np.ndarray:
    bits = np.frombuffer(arr.buffers()[0], dtype=np.uint8)
    return np.unpackbits(bits, bitorder="little", count=arr.offset + len(arr))[arr.offset:].astype(bool)


def to_numpy(arr: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """An Arrow column as numpy, as ``Array.to_numpy(zero_copy_only=False)`` gives it (nulls: NaN in a float column,
    an integer column with nulls becomes float64 with NaN; strings: an object array with None), read straight from
    the buffers (a view of them where the column is numeric, in one chunk and without nulls)."""
    import pyarrow as pa

    if isinstance(arr, pa.ChunkedArray):
        if arr.num_chunks == 1:
            arr = arr.chunk(0)
        elif arr.num_chunks == 0:
            arr = pa.Array.from_buffers(arr.type, 0, [None] * arr.type.num_buffers) if _numeric(arr.type) else arr.combine_chunks()
        else:
            return np.concatenate([to_numpy(c) for c in arr.chunks])
    t = arr.type
    n = len(arr)
    if _numeric(t):
        dtype = np.dtype(t.to_pandas_dtype())   # a numpy type for numeric types: pandas stays unimported
        buf = arr.buffers()[1]
        out = np.frombuffer(buf, dtype=dtype, count=n, offset=arr.offset * dtype.itemsize) if n else np.zeros(0, dtype)
        if arr.null_count:
            out = out.astype(np.float64 if dtype.kind in "iu" else dtype)
            out[~_valid(arr)] = np.nan
        return out
    if pa.types.is_boolean(t):
        bits = np.frombuffer(arr.buffers()[1], dtype=np.uint8) if n else np.zeros(0, np.uint8)
        out = np.unpackbits(bits, bitorder="little", count=arr.offset + n)[arr.offset:].astype(bool)
        if arr.null_count:
            out = out.astype(object)
            out[~_valid(arr)] = None
        return out
    if pa.types.is_dictionary(t):
        idx = to_numpy(arr.indices)
        values = to_numpy(arr.dictionary)
        if arr.null_count:
            ok = ~np.isnan(idx)
            out = np.full(n, None, dtype=object if values.dtype == object else np.float64)
            if values.dtype != object:
                out[:] = np.nan
            out[ok] = values[idx[ok].astype(np.int64)]
            return out
        return values[idx.astype(np.int64)] if len(values) else np.zeros(n, values.dtype)
    if pa.types.is_string(t) or pa.types.is_large_string(t):
        return np.array(arr.to_pylist(), dtype=object)
    return arr.to_numpy(zero_copy_only=False)


def _numeric(t: pa.DataType) -> bool:
    import pyarrow as pa

    return pa.types.is_integer(t) or (pa.types.is_floating(t) and not pa.types.is_float16(t))
