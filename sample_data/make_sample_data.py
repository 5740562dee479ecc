"""Regenerate sample_data/ (``make sample-data``): a simulated session with known truth, byte-for-byte deterministic.

    python sample_data/make_sample_data.py [--check]

Runs ``handpipe simulate`` with the fixed arguments below into this folder
(replacing glove/, rgbd/, truth/, README.md, simulation.json; this script is
kept), then the synchronised session into sync/, and checks the 20 MB budget.  ``--check`` regenerates into a temporary
folder and compares sha256 of every file with what is here (exit 1 on any
difference; a JSON or Parquet file whose floats differ by less than TOL, as they do on a CPU with other SIMD
kernels, passes), which is how CI proves the committed files come from this code.
"""
from __future__ import annotations

import hashlib
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
# 5 subjects (S1–S5 of Ficuciello et al.) × 14 grasps spanning the five Cobos families, both glove formats,
# 22-sensor glove at 40 Hz, 320 × 240 RGB-D frames (open hand + one per grasp), and 0.1 % of the
# glove rows corrupted like real links do (ingest quarantines them; truth/joints.parquet 'fault').
ARGS = ["--subjects", "5", "--seed", "0", "--glove", "22", "--rate", "40", "--image-size", "320x240", "--grasps", "default",
        "--faults", "0.001"]
# sync/: a synchronised session for fit sync / fit glove-calibration (docs/calibration.md): one subject, one raw
# glove stream at 100 Hz through a miscalibration, an RGB-D video at 5 Hz on the camera's own clock (240 x 180,
# colour JPEG: 2.6 MB for 35 s, what the 20 MB budget leaves)
SYNC_ARGS = ["--subjects", "1", "--seed", "3", "--glove", "22", "--rate", "100", "--image-size", "240x180",
             "--grasps", "cylinder_d40:hold,pen:write,sphere_d70:hold", "--camera-rate", "5", "--clock-offset", "0.37",
             "--clock-drift", "20", "--glove-miscalibration", "gain=0.1,offset_deg=5"]
GENERATED = ("glove", "rgbd", "truth", "README.md", "simulation.json", "sync")
BUDGET_BYTES = 20 * 1000 * 1000


def generate(out: Path) -> int:
    from handpipe.pipeline import cli

    return cli.main(["--quiet", "simulate", "--out", str(out), *ARGS]) or \
        cli.main(["--quiet", "simulate", "--out", str(out / "sync"), *SYNC_ARGS])


def tree(root: Path) -> dict[str, str]:
    out = {}
    for name in GENERATED:
        p = root / name
        files = [p] if p.is_file() else sorted(q for q in p.rglob("*") if q.is_file()) if p.exists() else []
        for f in files:
            out[str(f.relative_to(root))] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


# Floats differ between CPUs: numpy and OpenBLAS pick SIMD kernels (AVX2, AVX-512) per machine and round their sums
# and transcendental functions differently, and the simulation's iterative solves (grasp postures, sensor fits)
# carry that to their own tolerance (seen on an AVX2-only host against files made on an AVX-512 one: 1 ulp in JSON
# files, up to 3e-8 rad in truth joints and 1e-6 px in marker pixels). A JSON or Parquet file whose bytes differ still
# passes when every float equals to TOL (relative and absolute); a change to the generator moves values far more.
TOL = 1e-6


def _close_json(a, b) -> bool:
    import math

    if isinstance(a, float) or isinstance(b, float):
        return isinstance(a, (int, float)) and isinstance(b, (int, float)) and (
            math.isclose(a, b, rel_tol=TOL, abs_tol=TOL) or (math.isnan(a) and math.isnan(b)))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_close_json(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_close_json(x, y) for x, y in zip(a, b))
    return a == b


def _close_parquet(a: Path, b: Path) -> bool:
    import json

    import numpy as np
    import pyarrow.parquet as pq

    ta, tb = pq.read_table(a, partitioning=None), pq.read_table(b, partitioning=None)
    if not ta.schema.remove_metadata().equals(tb.schema.remove_metadata()) or ta.num_rows != tb.num_rows:
        return False
    ma, mb = ta.schema.metadata or {}, tb.schema.metadata or {}
    if ma.keys() != mb.keys():
        return False
    for k in ma:
        if ma[k] != mb[k]:
            try:
                if not _close_json(json.loads(ma[k]), json.loads(mb[k])):
                    return False
            except ValueError:
                return False
    for name in ta.column_names:
        x, y = ta.column(name), tb.column(name)
        if x.type.equals(y.type) and str(x.type) in ("double", "float"):
            if not np.allclose(x.to_numpy(), y.to_numpy(), rtol=TOL, atol=TOL, equal_nan=True):
                return False
        elif not x.equals(y):
            return False
    return True


def same_values(a: Path, b: Path) -> bool:
    """Two files with different bytes hold the same values (floats to TOL): JSON and Parquet only."""
    import json

    if a.suffix == ".json":
        return _close_json(json.loads(a.read_text()), json.loads(b.read_text()))
    if a.suffix == ".parquet":
        return _close_parquet(a, b)
    return False


def main(argv: list[str]) -> int:
    if "--check" in argv:
        with tempfile.TemporaryDirectory() as d:
            code = generate(Path(d))
            if code:
                return code
            want, have = tree(Path(d)), tree(HERE)
            diff = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
            close = [k for k in diff if k in want and k in have and same_values(Path(d) / k, HERE / k)]
        diff = [k for k in diff if k not in close]
        if diff:
            print(f"sample_data differs from what the code generates in {len(diff)} file(s), e.g. {diff[:5]}; run make sample-data")
            return 1
        note = f" ({len(close)} of them equal to {TOL:g} in their floats, not byte for byte: this CPU's rounding)" if close else ""
        print(f"sample_data: {len(want)} files identical to a fresh run{note}")
        return 0
    code = generate(HERE)
    if code:
        return code
    size = sum((HERE / k).stat().st_size for k in tree(HERE))
    print(f"sample_data: {len(tree(HERE))} files, {size / 1e6:.1f} MB (budget {BUDGET_BYTES / 1e6:.0f} MB)")
    if size > BUDGET_BYTES:
        print("error: sample data exceeds its 20 MB budget; reduce subjects/grasps/rate/image size in ARGS")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
