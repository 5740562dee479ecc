"""schemas/arrays.py: Arrow arrays built from and read into numpy by their buffers equal pyarrow's own conversions
(which import pandas), and a fingertips ``fit retarget`` imports no pandas at all."""
from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pyarrow as pa
import pytest

from handpipe.schemas import arrays

COLUMNS = [
    pa.array([1.5, None, -3.0, 4.25]),
    pa.array([1.5, float("nan"), 2.0], pa.float32()),
    pa.array([1, None, 3], pa.int64()),
    pa.array([7, 8, 9], pa.int32()),
    pa.array([0, 255], pa.uint8()),
    pa.array([True, None, False, True]),
    pa.array([True, False] * 5),
    pa.array(["a", None, "Tasse mit Henkel ☕", ""]),
    pa.array(["x", "y", None, "x"]).dictionary_encode(),
    pa.array([], pa.float64()),
    pa.array([], pa.string()),
]


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    if a.dtype.kind == "f" or b.dtype.kind == "f":
        return a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    return a.dtype == b.dtype and a.tolist() == b.tolist()


@pytest.mark.parametrize("col", COLUMNS, ids=lambda c: str(c.type))
def test_to_numpy_equals_pyarrows_conversion_whole_sliced_and_chunked(col):
    for c in (col, col.slice(1), pa.chunked_array([col, col.slice(1)], col.type), pa.chunked_array([], col.type)):
        want = c.to_numpy() if isinstance(c, pa.ChunkedArray) else c.to_numpy(zero_copy_only=False)
        if pa.types.is_dictionary(c.type):   # (pyarrow 26's ChunkedArray.to_numpy shows a null of a dictionary as a value)
            want = np.array(c.to_pylist(), dtype=object)
        assert _same(arrays.to_numpy(c), want), (c, arrays.to_numpy(c), want)


@pytest.mark.parametrize("values, typ", [
    (np.array([1.0, np.nan, 3.0]), pa.float64()),
    (np.array([1.0, np.nan, 3.0]), pa.int64()),
    (np.array([1, 2, 3]), pa.int32()),
    (np.array([True, False]), pa.bool_()),
    (np.array(["S1", None, float("nan"), "S2"], dtype=object), pa.string()),
    (np.array([1.0, None, 2.0], dtype=object), pa.float64()),
    (np.zeros(0), pa.float64()),
])
def test_from_values_equals_pa_array_from_pandas(values, typ):
    got = arrays.from_values(values, typ)
    got.validate(full=True)
    assert got.equals(pa.array(values, type=typ, from_pandas=True))


def test_from_values_refuses_fractions_for_integers_and_from_numpy_unknown_dtypes():
    with pytest.raises(TypeError, match="whole numbers"):
        arrays.from_values(np.array([1.5]), pa.int64())
    with pytest.raises(TypeError, match="expected a numeric or boolean column"):
        arrays.from_numpy(np.array(["a"]))


def test_nan_as_null_and_strings_and_constant_columns():
    c = pa.chunked_array([pa.array([1.0, float("nan")]), pa.array([float("nan"), 2.0])])
    assert arrays.nan_as_null(c).to_pylist() == [1.0, None, None, 2.0]
    assert arrays.nan_as_null(pa.array(["a"])).to_pylist() == ["a"]
    s = arrays.strings(["ä", None, "bc"])
    s.validate(full=True)
    assert s.equals(pa.array(["ä", None, "bc"], pa.string()))
    for value in ("grasp", "", None):
        for m in (0, 3):
            k = arrays.const_string(value, m)
            k.validate(full=True)
            assert k.equals(pa.array([value] * m, type=pa.string()))


def test_compute_by_name_and_distinct_equal_pyarrow_compute_and_np_unique():
    import pyarrow.compute as pc

    col = pa.chunked_array([pa.array(["b", None, "a"]).dictionary_encode(), pa.array(["a", "c", None]).dictionary_encode()])
    assert arrays.cast(col, pa.string()).equals(pc.cast(col, pa.string()))
    assert arrays.compute("dictionary_encode", pa.array(["x", "y", "x"])).equals(pc.dictionary_encode(pa.array(["x", "y", "x"])))
    f = pa.array([1.0, np.nan, 3.0])
    assert arrays.compute("if_else", arrays.compute("is_nan", f), pa.scalar(None, pa.float64()), f).equals(
        pc.if_else(pc.is_nan(f), pa.scalar(None, pa.float64()), f))
    with pytest.raises(pa.ArrowInvalid):   # safe, as pc.cast: 1.5 is no integer
        arrays.cast(pa.array([1.0, 1.5]), pa.int64())
    t = pa.table({"a": [2, None, 1, 2, 1], "b": [1.0, 2.0, None, 0.0, 5.0]})
    keys = [("a", "ascending", "at_end"), ("b", "descending", "at_end")]
    idx = arrays.compute("sort_indices", t, options=arrays.sort_options(keys))
    assert idx.equals(pc.sort_indices(t, sort_keys=keys)) and idx.to_pylist() == [4, 2, 0, 3, 1]
    assert arrays.compute("take", t, idx).equals(t.take(idx))
    rng = np.random.default_rng(3)
    for v in (rng.integers(0, 5, 40), rng.integers(0, 5, 40).astype(str), np.array([], float), np.array([7])):
        np.testing.assert_array_equal(arrays.distinct(v), np.unique(v))


def test_fit_retarget_of_a_fingertips_table_imports_no_pandas(tmp_path):
    """pyarrow imports pandas (0.2-0.4 s of a fresh process) on its first pa.array / to_numpy / pyarrow.dataset:
    the fingertips command reads, solves and writes without them, for every objective."""
    import pyarrow.parquet as pq

    from handpipe.stages.handmodel import load_hand

    h = load_hand("dexmart")
    tips = h.fingertips(h.random_path(80, 4, 3))
    cols = {"subject": pa.array(["S1"] * 80), "sample": pa.array(np.arange(80)), "trial": pa.array(["t1"] * 80),
            "frame": pa.array(np.arange(80))}
    for i, f in enumerate(h.fingers):
        for k, a in enumerate("xyz"):
            cols[f"{f}_tip_{a}"] = pa.array(tips[:, i, k])
    src = tmp_path / "tips.parquet"
    pq.write_table(pa.table(cols), src)
    code = textwrap.dedent(f"""
        import sys
        from handpipe.pipeline.cli import main
        for obj in ("position", "vector", "dexpilot"):
            rc = main(["fit", "retarget", "--fingertips", {str(src)!r}, "--robot", "dexmart", "--objective", obj,
                       "--align", "none", "--no-scale", "--out", {str(tmp_path)!r} + "/ds_" + obj])
            assert rc == 0, rc
            # LAPACK without scipy.linalg; the seeds' KD-tree (every frame of vector / DexPilot) is pykdtree's
            print(sorted(m for m in ("scipy.linalg", "scipy.spatial") if m in sys.modules))
        print(sorted(m for m in sys.modules if m == "pandas" or m.startswith("pandas.")))
        # Arrow compute functions by name, np.unique's stand-in: neither import is paid (35-40 and 15-20 ms)
        print(sorted(m for m in ("pyarrow.compute", "numpy.ma") if m in sys.modules))
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    lines = p.stdout.strip().splitlines()
    assert lines[-1] == "[]" and lines[-2] == "[]" and lines.count("[]") == 5, p.stdout[-500:]
    t = pq.read_table(tmp_path / "ds_position" / "retarget" / "dexmart.parquet")
    assert t.num_rows == 80 and t.column("reached").to_pylist() == [True] * 80


def test_the_solvers_lapack_is_scipys_without_importing_scipy_linalg():
    code = textwrap.dedent("""
        import sys
        from handpipe.stages import ik
        f = ik.lapack()
        assert "scipy.linalg" not in sys.modules
        import scipy.linalg.lapack
        print(f.dpbsv is scipy.linalg.lapack.dpbsv and f.dptsv is scipy.linalg.lapack.dptsv)
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0 and p.stdout.strip() == "True", p.stderr[-2000:]
