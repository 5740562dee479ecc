"""The sensor -> 24-DoF human model (+ wrist) map, as data (Cobos et al.; docs/ingest-glove.md).

A mapping file (``schemas/gloves/mapping_human24_default.json`` is the
documented default) gives each output joint as a linear combination of
calibrated sensor angles, and optionally an ``estimate`` rule in terms of other
output joints, used when one of its sensors is not in the glove layout (DIP =
2/3·PIP on an 18-sensor glove).  For a given layout everything composes into
one matrix ``A`` (outputs × sensors), so ``apply`` is a single matmul and
``to_sensors`` is its least-squares inverse.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from handpipe.schemas import HUMAN24_JOINTS, WRIST_JOINTS, SchemaError, load_data_file
from handpipe.schemas.errors import InputError

from .layouts import Layout

DEFAULT_MAPPING = "mapping_human24_default"
OUTPUTS = HUMAN24_JOINTS + WRIST_JOINTS


@dataclass
class SensorMapping:
    name: str
    layout: Layout
    inputs: tuple[str, ...]          # sensor names (layout order)
    outputs: tuple[str, ...]         # joint names
    matrix: np.ndarray               # (n_out, n_in)
    estimated: tuple[str, ...]       # outputs not measured with this layout

    def apply(self, sensor_rad: np.ndarray, columns: Sequence[int] | None = None) -> np.ndarray:
        """(n, n_sensors) calibrated sensor angles -> (n, n_outputs) joint angles (rad).

        ``columns`` picks the sensor columns out of a wider array (e.g. the 23 CyberGlove
        slots of a GraspDB file) block by block, without copying the whole input."""
        s = np.asarray(sensor_rad, dtype=np.float64)
        k = s.shape[1] if s.ndim == 2 and columns is None else (len(columns) if columns is not None else -1)
        if s.ndim != 2 or k != len(self.inputs):
            raise InputError(f"mapping {self.name}: expected sensor angles of shape (n, {len(self.inputs)}), found {s.shape}")
        # 1024-row blocks: cache-resident, and small enough that OpenBLAS stays on one thread
        # (its threads were 8x slower here on a busy 2-core machine); one output allocation
        # column-major output: every joint column is contiguous, so it goes to Arrow/Parquet without a copy
        out = np.empty((len(s), len(self.outputs)), order="F")
        if columns is not None:
            unused = np.setdiff1d(np.arange(s.shape[1]), columns)
            if len(unused) and not np.isfinite(s[:, unused]).all():   # 0 * nan would leak into joints
                s, columns = s[:, np.asarray(columns)], None
        if columns is None:
            mt = np.ascontiguousarray(self.matrix.T)
        else:  # zero rows for the columns not used: no per-block gather
            mt = np.zeros((s.shape[1], len(self.outputs)))
            mt[np.asarray(columns)] = self.matrix.T
        if s.flags.f_contiguous and s.shape[1] > 1:
            # column-major input (the ingest's sensor table): out.T = M · s.T, 1,024 frames at a time, straight into
            # the output's columns (s.T and out.T are row-major): no scatter of a row-major block into the columns,
            # a third of the time, the same bits (every output is the same dot product over the sensors)
            mT, sT, oT = np.ascontiguousarray(mt.T), s.T, out.T

            def run(lo: int, hi: int) -> None:
                for r in range(lo, hi, 1024):
                    e = min(r + 1024, hi)
                    np.matmul(mT, sT[:, r:e], out=oT[:, r:e])
        else:
            def run(lo: int, hi: int) -> None:
                tmp = np.empty((1024, len(self.outputs)))   # row-major block (what BLAS is fast at), then into the columns
                for r in range(lo, hi, 1024):
                    e = min(r + 1024, hi)
                    np.matmul(s[r:e], mt, out=tmp[:e - r])
                    out[r:e] = tmp[:e - r]

        n = len(s)
        threads = min(2, os.cpu_count() or 1)
        if threads > 1 and n >= 1 << 17:   # two halves on two threads (matmul releases the GIL)
            import threading

            half = (n // 2 // 1024) * 1024
            th = threading.Thread(target=run, args=(half, n))
            th.start()
            try:
                run(0, half)
            finally:
                th.join()
        else:
            run(0, n)
        return out

    def to_sensors(self, joints: np.ndarray) -> np.ndarray:
        """Least-squares sensor angles whose mapping is closest to ``joints`` (n, n_outputs)."""
        j = np.asarray(joints, dtype=np.float64)
        if j.ndim != 2 or j.shape[1] != len(self.outputs):
            raise InputError(f"mapping {self.name}: expected joint angles of shape (n, {len(self.outputs)}), found {j.shape}")
        return j @ np.linalg.pinv(self.matrix).T

    @property
    def estimated_label(self) -> str:
        return ",".join(self.estimated)


def _read(spec: str | Path) -> tuple[dict, str]:
    s = str(spec)
    if s not in (DEFAULT_MAPPING, "default") and not Path(s).is_file():
        raise InputError(f"{s}: expected a glove mapping JSON/YAML file (or 'default'), found nothing there")
    f = load_data_file("gloves", DEFAULT_MAPPING if s == "default" else s, "glove mapping")
    return f.data, str(f.path)


def _coef(w, source: str, joint: str, term: str) -> float:
    """A mapping coefficient: a finite number (not a string, bool or null)."""
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not np.isfinite(w):
        raise SchemaError(f"{source}: joint {joint!r}: expected a finite number as the coefficient of {term!r}, found {w!r}")
    return float(w)


def load_mapping(spec: str | Path, layout: Layout, sensors: Sequence[str] | None = None) -> SensorMapping:
    """Compose the mapping for ``layout`` (inputs: ``sensors``, default the layout's active sensors)."""
    d, source = _read(spec)
    for key in ("outputs", "joints"):
        if key not in d:
            raise SchemaError(f"{source}: glove mapping is missing field {key!r}")
    if not isinstance(d, dict) or not isinstance(d.get("outputs"), list) or not isinstance(d.get("joints"), dict):
        raise SchemaError(f"{source}: expected a glove mapping with an 'outputs' list and a 'joints' object")
    outputs = tuple(str(o) for o in d["outputs"])
    inputs = tuple(sensors) if sensors is not None else layout.sensors
    col = {s: i for i, s in enumerate(inputs)}
    rows: dict[str, np.ndarray] = {}
    est: set[str] = set()
    joints = d["joints"]
    unknown = [j for j in joints if j not in outputs]
    if unknown:
        raise SchemaError(f"{source}: joints {unknown} are not in the mapping's 'outputs'")

    def row(j: str, stack: tuple[str, ...] = ()) -> np.ndarray:
        if j in rows:
            return rows[j]
        if j in stack:
            raise SchemaError(f"{source}: estimate rules form a cycle through {j!r}")
        spec_j = joints.get(j)
        if spec_j is not None and (not isinstance(spec_j, dict) or not isinstance(spec_j.get("terms", {}), dict)
                                   or not isinstance(spec_j.get("estimate", {}), dict)):
            raise SchemaError(f"{source}: joint {j!r}: expected an object with 'terms' (and 'estimate') mappings, found {type(spec_j).__name__}")
        if spec_j is None:
            raise SchemaError(f"{source}: output joint {j!r} has no entry in 'joints'")
        r = np.zeros(len(inputs))
        terms = spec_j.get("terms", {})
        names = {t: (layout.resolve(t) or t) for t in terms}
        bad = [t for t, n in names.items() if n not in layout.slot_names and n not in col]
        if bad:
            raise SchemaError(f"{source}: joint {j!r}: unknown sensor(s) {bad} (layout {layout.name} names them {list(layout.sensors)[:4]}...)")
        if all(n in col for n in names.values()):
            for t, w in terms.items():
                r[col[names[t]]] += _coef(w, source, j, t)
            if spec_j.get("estimated"):
                est.add(j)
        elif "estimate" in spec_j:
            for other, w in spec_j["estimate"].items():
                if other not in outputs:
                    raise SchemaError(f"{source}: joint {j!r}: estimate uses {other!r}, which is not an output")
                r += _coef(w, source, j, other) * row(other, stack + (j,))
            est.add(j)
        else:
            missing = [n for n in names.values() if n not in col]
            raise InputError(f"{source}: joint {j!r} needs sensor(s) {missing}, which layout {layout.name} does not measure, "
                             "and has no 'estimate' rule; add one to the mapping")
        rows[j] = r
        return r

    m = np.vstack([row(j) for j in outputs]) if outputs else np.zeros((0, len(inputs)))
    return SensorMapping(d.get("name", Path(source).stem), layout, inputs, outputs, m,
                         tuple(j for j in outputs if j in est))
