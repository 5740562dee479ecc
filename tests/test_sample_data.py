"""sample_data/ is exactly what the code generates (the committed files once drifted by 156 files unnoticed): byte for
byte, but for floats that another CPU rounds differently (make_sample_data.TOL)."""
from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.slow  # regenerates the whole sample session: ~30 s of CPU; still runs in CI
def test_sample_data_is_byte_identical_to_a_fresh_run(repo):
    r = subprocess.run([sys.executable, str(repo / "sample_data" / "make_sample_data.py"), "--check"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "identical to a fresh run" in r.stdout


def test_the_check_forgives_rounding_but_not_a_changed_value(repo, tmp_path):
    """Across CPUs the floats of JSON and Parquet files may differ in their last digits (SIMD kernels); the check
    accepts that, and nothing larger: a value off by 1e-4, another column, or any other file type still differs."""
    import importlib.util
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    spec = importlib.util.spec_from_file_location("make_sample_data", repo / "sample_data" / "make_sample_data.py")
    msd = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(msd)

    def pair(name, a, b):
        pa_, pb_ = tmp_path / f"a_{name}", tmp_path / f"b_{name}"
        if name.endswith(".json"):
            pa_.write_text(json.dumps(a)), pb_.write_text(json.dumps(b))
        else:
            pq.write_table(a, pa_), pq.write_table(b, pb_)
        return msd.same_values(pa_, pb_)

    x = {"gain": [0.123456789, 2.0], "name": "S1"}
    assert pair("1.json", x, {"gain": [0.123456789 + 1e-15, 2.0], "name": "S1"})
    assert not pair("2.json", x, {"gain": [0.123556789, 2.0], "name": "S1"})
    assert not pair("3.json", x, {"gain": [0.123456789, 2.0], "name": "S2"})
    t = pa.table({"q": [0.25, 1.5], "s": ["a", "b"]})
    assert pair("4.parquet", t, pa.table({"q": [0.25 + 3e-8, 1.5], "s": ["a", "b"]}))
    assert not pair("5.parquet", t, pa.table({"q": [0.2501, 1.5], "s": ["a", "b"]}))
    assert not pair("6.parquet", t, pa.table({"q": [0.25, 1.5], "s": ["a", "c"]}))
    assert not pair("7.parquet", t, pa.table({"q": [0.25, 1.5], "r": ["a", "b"]}))
    (tmp_path / "a.txt").write_text("1.0"), (tmp_path / "b.txt").write_text("1.0000001")
    assert not msd.same_values(tmp_path / "a.txt", tmp_path / "b.txt")
