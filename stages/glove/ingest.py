"""Raw glove arrays -> ``glove_sensors`` / ``glove`` Arrow tables + quarantine rows (pure: no file writing).

``ingest_recording`` takes a ``RawRecording`` (from ``formats``), selects the
layout's channels, calibrates (raw readings) or converts (deg) to radians,
rejects non-finite rows, angles no hand can reach (|angle| > 2π rad) and timestamps going backwards, maps sensors onto the
24-DoF human model (+ wrist) and attaches labels.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

import numpy as np

from handpipe.schemas import MAX_ABS_ANGLE, arrays
from handpipe.schemas.errors import InputError

from .annotations import phase_from_intervals
from .calibration import Calibration, IdentityCalibration
from .formats import N_SLOTS, RawRecording
from .layouts import Layout, channel_count_hint, layout_for_sensor_count
from .mapping import SensorMapping

if TYPE_CHECKING:  # pandas only for the DataFrame views of a result: the partition tasks' hot path is Arrow
    import pandas as pd
    import pyarrow as pa

QUARANTINE_COLUMNS = ("source", "line", "reason", "content")
_DIP_PIP_SLOTS = ((6, 5), (10, 9), (14, 13), (18, 17))   # 0-based (dip, pip) slots


@dataclass
class IngestResult:
    # the two frame tables as Arrow (columns straight from the numpy arrays, no copy): what the partition
    # tasks write as Parquet parts; ``sensors`` / ``glove`` give them as DataFrames
    sensors_table: pa.Table
    glove_table: pa.Table
    quarantine_table: pa.Table   # source, line, reason, content
    n_rows: int           # data rows seen (kept + quarantined)
    n_bad: int
    info: dict = field(default_factory=dict)
    # the quarantine in its four groups (format rejects, non-finite or unreachable values, bad time, time going back): a recording
    # ingested in chunks puts its chunks' groups back in this order
    quarantine_groups: list = field(default_factory=list)

    @property
    def sensors(self) -> pd.DataFrame:
        return _to_pandas(self.sensors_table)

    @property
    def quarantine(self) -> pd.DataFrame:
        return self.quarantine_table.to_pandas()

    @property
    def glove(self) -> pd.DataFrame:
        return _to_pandas(self.glove_table)


def _to_pandas(t: pa.Table) -> pd.DataFrame:
    import pandas as pd
    import pyarrow as pa

    return t.to_pandas(types_mapper={pa.string(): pd.StringDtype("pyarrow")}.get)


def _median(x: np.ndarray) -> float:
    """``np.median`` of a 1-D array, by the same partition and mean.  ``np.median`` imports numpy.ma on its
    first call (25-40 ms in every fresh worker process of ``ingest glove``, measured); NaNs give NaN as there."""
    n = len(x)
    if not n or np.isnan(x).any():
        return float("nan")
    k = n // 2
    if n % 2:
        return float(np.partition(x, k)[k])
    p = np.partition(x, (k - 1, k))
    return float((p[k - 1] + p[k]) / 2)


def dips_are_estimates(slots23: np.ndarray) -> bool:
    """True when every DIP slot is a function of its PIP slot (or constant): an 18-sensor glove
    whose software filled the DIP slots in (as in GraspDB14)."""
    v = np.asarray(slots23)
    if len(v) < 10:
        return False
    for d, p in _DIP_PIP_SLOTS:
        pip, dip = v[:, p], v[:, d]
        if np.ptp(dip) == 0:
            continue
        if len(np.unique(pip)) < 5:
            return False
        o = np.argsort(pip)   # any order within equal PIPs: "all DIPs of a PIP equal" does not depend on it
        ps, ds = pip[o], dip[o]
        same = ps[1:] == ps[:-1]
        if not np.all(ds[1:][same] == ds[:-1][same]):
            return False
    return True


def dip_evidence(slots23: np.ndarray) -> dict:
    """What ``dips_are_estimates`` needs from one chunk of a recording, to decide for the whole:
    rows, and per DIP/PIP pair (DIP min, DIP max, distinct PIPs up to 5, DIP a function of PIP in the chunk).

    Distinct PIPs are only compared with 5, so they are counted up to 5; and a first block of rows in which
    the DIP is not a function of the PIP settles that without sorting the whole chunk (a 22-sensor glove)."""
    v = np.asarray(slots23)
    pairs = []
    if len(v):   # the DIP columns gathered into contiguous rows first: min/max of a strided column is 3x slower
        dips = np.ascontiguousarray(v[:, [d for d, _ in _DIP_PIP_SLOTS]].T)
        dmin, dmax = dips.min(axis=1), dips.max(axis=1)
    for k, (d, p) in enumerate(_DIP_PIP_SLOTS):
        pip, dip = v[:, p], v[:, d]
        if not len(v):
            pairs.append((None, None, 0, True))
            continue
        lo, hi = float(dmin[k]), float(dmax[k])
        head = _pip_function(pip[:4096], dip[:4096])
        if head[1] >= 5 and not head[0]:
            pairs.append((lo, hi, 5, False))
            continue
        func, distinct = _pip_function(pip, dip) if len(v) > 4096 else head
        pairs.append((lo, hi, min(distinct, 5), func))
    return {"rows": int(len(v)), "pairs": pairs}


def _pip_function(pip: np.ndarray, dip: np.ndarray) -> tuple[bool, int]:
    """(every DIP value a function of its PIP value, distinct PIPs)"""
    o = np.argsort(pip)   # unstable (SIMD) sort: neither answer depends on the order of equal PIPs
    ps, ds = pip[o], dip[o]
    same = ps[1:] == ps[:-1]
    return bool(np.all(ds[1:][same] == ds[:-1][same])), int((~same).sum() + 1)


def dips_are_estimates_merged(evidence: Sequence[dict]) -> bool:
    """``dips_are_estimates`` of a recording from its chunks' ``dip_evidence``.  Exact, except that DIPs that
    are a function of the PIPs in every chunk are taken to be the same function across chunks, and the
    distinct PIPs of the whole are at least those of its richest chunk."""
    if sum(e["rows"] for e in evidence) < 10:
        return False
    for k in range(len(_DIP_PIP_SLOTS)):
        ps = [e["pairs"][k] for e in evidence if e["rows"]]
        lo, hi = min(p[0] for p in ps), max(p[1] for p in ps)
        if hi - lo == 0:
            continue
        if max(p[2] for p in ps) < 5 and sum(p[2] for p in ps) < 5:
            return False
        if not all(p[3] for p in ps):
            return False
    return True


def _rows_finite(v: np.ndarray) -> bool:
    """True if every value is finite, from the row sums (a sum is finite only if all its terms are): one pass and
    no (n, k) mask. False may also mean a sum overflowed: the caller then checks the values themselves."""
    with np.errstate(over="ignore", invalid="ignore"):
        return bool(np.isfinite(v.sum(axis=1)).all())


def finite_slots(rec: RawRecording) -> np.ndarray:
    v = rec.values
    if _rows_finite(v):   # the usual case: no copy
        return v
    fin = np.isfinite(v).all(axis=1)
    return v if fin.all() else v[fin]


def auto_layout(rec: RawRecording) -> Layout:
    """Layout from the channel count; 23-slot data is 18-sensor when its DIPs are functions of PIPs."""
    k = rec.values.shape[1]
    estimated = False
    if k == N_SLOTS:
        estimated = dips_are_estimates(rec.values[np.isfinite(rec.values).all(axis=1)])
    layout = layout_for_sensor_count(k, estimated)
    if layout is None:
        line = int(rec.line[0]) if len(rec.line) else None   # the file's field count, as on its first data row
        raise InputError.at(rec.source, line, f"{channel_count_hint()} glove channels (or a `layout` file)", f"{k} channels",
                            param="layout")
    return layout


def _columns_f(v: np.ndarray, cols: np.ndarray, block: int = 4096) -> np.ndarray:
    """``v[:, cols]`` as a column-major array (each column contiguous: to Arrow without a copy), gathered 4,096 rows
    at a time: the rows of a block stay in cache while they are spread over the columns (11 -> 8 ms for 125 k
    rows of 22 of 23 columns)."""
    out = np.empty((len(v), len(cols)), order="F")
    for r in range(0, len(v), block):
        out[r:r + block] = np.take(v[r:r + block], cols, axis=1)
    return out


def select_channels(rec: RawRecording, layout: Layout) -> np.ndarray:
    """(n, layout.n_sensors) channel values in layout order."""
    v = rec.values
    k = v.shape[1]
    if rec.channel_names:
        names = [layout.resolve(c) for c in rec.channel_names]
        if all(n is not None for n in names):
            missing = [s for s in layout.sensors if s not in names]
            if missing:
                raise InputError.at(rec.source, int(rec.line[0]) - 1 if len(rec.line) else None,
                                    f"a column for every sensor of {layout.name}", f"no column for {', '.join(missing)}")
            return v[:, [names.index(s) for s in layout.sensors]]
    if k == N_SLOTS:
        return _columns_f(v, np.asarray(layout.active_slots))
    if k == layout.n_sensors:
        return v
    raise InputError.at(rec.source, None, f"{layout.n_sensors} sensor channels ({layout.name}) or {N_SLOTS} CyberGlove slots",
                        f"{k} channels", "give the matching `layout`", param="layout")


def _bad_frame(source: str, line: np.ndarray, idx: np.ndarray, reasons: Sequence[str], content: Sequence[str]) -> pa.Table:
    return quarantine_rows([source] * len(idx), line[idx], reasons, content)


def quarantine_rows(source: Sequence[str], line: Sequence[int], reason: Sequence[str], content: Sequence[str]) -> pa.Table:
    """Quarantine rows (source, line, reason, content) as an Arrow table."""
    import pyarrow as pa

    return pa.Table.from_arrays([arrays.strings(source), arrays.from_numpy(np.asarray(line, dtype=np.int64)), arrays.strings(reason), arrays.strings(content)],
                                names=list(QUARANTINE_COLUMNS))


def ingest_recording(rec: RawRecording, *, layout: Layout, calibration: Calibration | None, mapping: SensorMapping,
                     subject: str, session: str, trial: str, rate: float | None = None,
                     intervals: Sequence[tuple[int, int, str]] | None = None,
                     labels: dict[str, str | None] | None = None,
                     t_floor: float = -np.inf, t_origin: float | None = None) -> IngestResult:
    """One recording -> (glove_sensors, glove, quarantine) DataFrames; see the module docstring.

    A chunk of a recording passes what the rows before it decide: ``t_floor``, the latest timestamp
    of the earlier valid rows (a row before it goes backwards), and ``t_origin``, the timestamp of the
    recording's first kept row (t counts from it).  ``info`` then also gives the chunk's first and
    latest valid rows (``first_valid``, ``latest_valid``: row indices into ``rec``) and the kept t's
    first, last and step counts (``t_first``, ``t_last``, ``dt_values``, ``dt_counts``)."""
    src = rec.source
    ch = select_channels(rec, layout)
    if rec.units == "raw":
        if calibration is None:
            raise InputError.at(src, None, "a `calibration` file for raw (uncalibrated) sensor readings",
                                "no calibration", "Shadow .yaml/.cal, GraspIt! .txt or handpipe .json", param="calibration")
        cal = calibration
    else:
        if calibration is not None and not isinstance(calibration, IdentityCalibration):
            raise InputError.at(src, None, "raw readings for `calibration`", f"angles in {rec.units}",
                                "drop `calibration`, or say units=raw", param=("calibration", "units"))
        cal = IdentityCalibration(layout.sensors, "deg" if rec.units == "deg" else "rad")
    n = len(ch)
    quarantine = [quarantine_rows([src] * len(rec.bad), [b.line for b in rec.bad], [b.reason for b in rec.bad],
                                  [b.content for b in rec.bad]), None, None, None]
    keep = np.ones(n, dtype=bool)
    sens = cal.apply(ch) if n else np.zeros((0, len(cal.outputs)))
    # non-finite readings (the usual case, none, settled by the row sums)
    fin = None if _rows_finite(sens) else np.isfinite(sens)
    bad_nf = np.zeros(n, dtype=bool) if fin is None else ~fin.all(axis=1)
    reasons: list[str] = []
    if bad_nf.any():
        idx = np.flatnonzero(bad_nf)
        for i in idx:   # only the rejected rows: a loop over failures, not frames
            raw_bad = np.flatnonzero(~np.isfinite(ch[i])) if np.issubdtype(ch.dtype, np.floating) else np.zeros(0, int)
            if len(raw_bad):
                reasons.append(f"expected finite sensor values, found {ch[i, raw_bad[0]]} in {layout.sensors[raw_bad[0]]}")
            else:
                j = int(np.flatnonzero(~fin[i])[0])
                reasons.append(f"expected a finite calibrated angle, found {sens[i, j]} in {cal.outputs[j]}")
        keep &= ~bad_nf
    # angles no hand can reach (|angle| > 2π rad: a damaged value, or degrees read as rad); min/max first, no (n, k) mask
    kept_sens = sens if keep.all() else sens[keep]
    big = bool(kept_sens.size) and (kept_sens.max() > MAX_ABS_ANGLE or kept_sens.min() < -MAX_ABS_ANGLE)
    bad_range = np.zeros(n, dtype=bool)
    if big:
        with np.errstate(invalid="ignore"):   # NaN rows are already out
            over = np.abs(sens) > MAX_ABS_ANGLE
        bad_range = keep & over.any(axis=1)
        ridx = np.flatnonzero(bad_range)
        for i in ridx:
            j = int(np.flatnonzero(over[i])[0])
            reasons.append(f"expected a joint angle within ±{MAX_ABS_ANGLE:.3f} rad (2π: beyond any joint's range), "
                           f"found {sens[i, j]:g} rad in {cal.outputs[j]}")
        keep &= ~bad_range
        # most rows out of range: the whole file is in other units (degrees read as rad)
        if rec.units == "rad" and len(ridx) > 0.01 * n:
            info_units = {"rows": int(len(ridx)), "max": float(np.nanmax(np.abs(sens[ridx])))}
        else:
            info_units = None
    else:
        info_units = None
    bad_vals = bad_nf | bad_range
    if bad_vals.any():
        # one quarantine group for both (in row order): non-finite and unreachable readings
        idx = np.flatnonzero(bad_vals)
        order = np.argsort(np.concatenate([np.flatnonzero(bad_nf), np.flatnonzero(bad_range)]), kind="stable")
        reasons = [reasons[k] for k in order]
        quarantine[1] = _bad_frame(src, rec.line, idx, reasons, [" ".join(f"{x:g}" for x in ch[i])[:200] for i in idx])
    # time
    if rec.t is not None:
        t = np.asarray(rec.t, dtype=np.float64).copy()
        bad_t = ~np.isfinite(t) & keep
        if bad_t.any():
            idx = np.flatnonzero(bad_t)
            quarantine[2] = _bad_frame(src, rec.line, idx, [f"expected a finite timestamp, found {t[i]}" for i in idx],
                                       [f"t={t[i]}" for i in idx])
            keep &= ~bad_t
        tk = np.where(keep, t, -np.inf)
        prev = np.maximum(t_floor, np.concatenate([[-np.inf], np.maximum.accumulate(tk)[:-1]]))
        valid = np.flatnonzero(keep)
        first_valid = int(valid[0]) if len(valid) else None
        latest_valid = int(valid[np.argmax(t[valid])]) if len(valid) else None
        back = keep & (t < prev)
        if back.any():
            idx = np.flatnonzero(back)
            quarantine[3] = _bad_frame(src, rec.line, idx,
                                       [f"expected timestamps not going backwards, found t={t[i]:.6f} s after {prev[i]:.6f} s" for i in idx],
                                       [f"t={t[i]:.6f}" for i in idx])
            keep &= ~back
        if t_origin is not None:
            t = t - t_origin
        elif keep.any():
            t = t - t[np.flatnonzero(keep)[0]]   # seconds since the first kept row of the recording
        step = _median(np.diff(t[keep])) if keep.sum() > 1 else 0.0
        rate_hz = float(1.0 / step) if step > 0 else None
    else:
        r = rate or rec.meta.get("rate_hz")
        if not r or r <= 0:
            raise InputError.at(src, None, "timestamps in the file or a `rate` (Hz)", "neither", "add `rate` (samples per second)",
                                param="rate")
        t = rec.frame.astype(np.float64) / float(r)
        rate_hz = float(r)
    import pyarrow as pa

    qs = [q for q in quarantine if q is not None and len(q)]
    qdf = pa.concat_tables(qs) if qs else quarantine_rows([], [], [], [])
    ki = np.flatnonzero(keep) if not keep.all() else None
    sel = (lambda a: a[ki]) if ki is not None else (lambda a: a)
    sens_k = sel(sens)
    frame_k = sel(rec.frame).astype(np.int64)
    t_k = sel(t)
    m = len(frame_k)
    joints = mapping.apply(sens_k) if m else np.zeros((0, len(mapping.outputs)))
    # column-major: every column is contiguous, and goes to Arrow/Parquet without a copy (select_channels and
    # mapping.apply already give column-major arrays: no copy here then)
    sens_k, joints = np.asfortranarray(sens_k), np.asfortranarray(joints)
    labels = dict(labels or {})
    lab_cols: dict[str, object] = {}
    for k in ("grasp", "object", "phase"):
        if k in rec.labels and len(rec.labels[k]) == n:
            lab_cols[k] = sel(rec.labels[k])
        elif k == "phase" and intervals:
            lab_cols[k] = phase_from_intervals(frame_k, intervals)
        else:
            lab_cols[k] = labels.get(k)
        if k in labels and labels[k] is not None and k != "phase":
            lab_cols[k] = labels[k]   # an explicit sidecar value wins over per-row file labels
    base = {"subject": arrays.const_string(subject, m), "session": arrays.const_string(session, m), "trial": arrays.const_string(trial, m),
            "frame": arrays.from_numpy(frame_k), "t": arrays.from_numpy(np.asarray(t_k, dtype=np.float64))}
    for k, v in lab_cols.items():
        base[k] = arrays.strings(v) if isinstance(v, np.ndarray) else arrays.const_string(v, m)
    scols = {**base, **{s: arrays.from_numpy(sens_k[:, j]) for j, s in enumerate(cal.outputs)}}
    gcols = {**base, **{j: arrays.from_numpy(joints[:, i]) for i, j in enumerate(mapping.outputs)}, "estimated": arrays.const_string(mapping.estimated_label, m)}
    stab = pa.Table.from_arrays(list(scols.values()), names=list(scols))
    gtab = pa.Table.from_arrays(list(gcols.values()), names=list(gcols))
    info = {"layout": layout.name, "calibration": cal.model, "rate_hz": rate_hz, "frames": m,
            "duration_s": float(t_k[-1] - t_k[0]) if m > 1 else 0.0, "estimated": list(mapping.estimated)}
    if info_units:
        info["looks_like_degrees"] = info_units
    info["has_time"] = rec.t is not None
    if rec.t is not None and (t_origin is not None or np.isfinite(t_floor)):
        dv, dc = np.unique(np.diff(t_k), return_counts=True)
        info.update(first_valid=first_valid, latest_valid=latest_valid, t_first=float(t_k[0]) if m else None,
                    t_last=float(t_k[-1]) if m else None, dt_values=dv, dt_counts=dc)
    return IngestResult(stab, gtab, qdf, rec.n_rows, rec.n_rows - m, info, quarantine)
