"""Batches of joint-angle rows streamed from a table, and the row selection every fit applies.

A batch is a float64 joint matrix (rows × joints) with the id columns of its rows.  The pipeline
reads the table (``handpipe.pipeline.io.scan_table``) and hands raw batches to ``select_rows``,
which leaves out rows with non-finite joints or failing the filters and counts them.
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, ContextManager, Iterable, Iterator, Optional, Sequence

import numpy as np
import pandas as pd

from handpipe.schemas import MAX_ABS_ANGLE
from handpipe.schemas.errors import HandpipeError


@dataclass
class Batch:
    X: np.ndarray
    ids: pd.DataFrame
    row0: int                          # position of the batch's first row in the whole table
    n_read: int = 0                    # rows of the table this batch covers (kept or not)
    pos: Optional[np.ndarray] = None   # positions of the kept rows within the batch (None: all kept)


# rows -> fresh iterator of selected batches: rows(id_columns, counter)
Rows = Callable[[list, dict], Iterator[Batch]]


def positions(b: Batch) -> np.ndarray:
    """Positions of the batch's rows in the whole table."""
    return b.row0 + (b.pos if b.pos is not None else np.arange(len(b.X)))


def select_rows(raw: Iterable[tuple[np.ndarray, pd.DataFrame]], id_cols: list[str],
                filters: Optional[dict[str, list[str]]], counter: dict, *,
                joints: Optional[Sequence[str]] = None, label: str = "the table") -> Iterator[Batch]:
    """Joint matrix + id columns per batch; rows failing ``filters`` (column -> allowed values, compared as
    text) or with non-finite joints are left out and counted in ``counter`` (rows, nonfinite, filtered_out).
    A finite angle no hand can reach (|angle| > ``MAX_ABS_ANGLE``, 2π rad: a damaged value, or degrees) is an
    error naming ``label``, the joint (of ``joints``) and the row: a fit of it would only give overflows."""
    filters = filters or {}
    row0 = 0
    for X, df in raw:
        n = len(X)
        keep = np.isfinite(X).all(axis=1)
        _check_reachable(X, row0, joints, label)
        counter["nonfinite"] = counter.get("nonfinite", 0) + int((~keep).sum())
        if filters:
            ok = np.ones(n, dtype=bool)
            for c, vals in filters.items():
                ok &= df[c].astype("string").isin(vals).fillna(False).to_numpy(dtype=bool)
            counter["filtered_out"] = counter.get("filtered_out", 0) + int((keep & ~ok).sum())
            keep &= ok
        ids = df[[c for c in id_cols if c in df.columns]]
        if keep.all():
            counter["rows"] = counter.get("rows", 0) + n
            yield Batch(X, ids.reset_index(drop=True), row0, n)
        else:
            idx = np.flatnonzero(keep)
            counter["rows"] = counter.get("rows", 0) + len(idx)
            yield Batch(X[idx], ids.iloc[idx].reset_index(drop=True), row0, n, idx)
        row0 += n


def _check_reachable(X: np.ndarray, row0: int, joints: Optional[Sequence[str]], label: str) -> None:
    if not X.size:
        return
    with np.errstate(invalid="ignore"):
        hi, lo = np.nanmax(X, initial=-np.inf), np.nanmin(X, initial=np.inf)   # inf rows are the non-finite ones
    if (np.isfinite(hi) and hi > MAX_ABS_ANGLE) or (np.isfinite(lo) and lo < -MAX_ABS_ANGLE):
        with np.errstate(invalid="ignore"):
            bad = np.isfinite(X) & (np.abs(X) > MAX_ABS_ANGLE)
        r, j = (int(a[0]) for a in np.nonzero(bad))
        n_bad = int(bad.any(axis=1).sum())
        name = joints[j] if joints is not None else f"column {j + 1}"
        raise HandpipeError(f"{label}: row {row0 + r}: expected joint angles within ±{MAX_ABS_ANGLE:.3f} rad (2π), found "
                            f"{X[r, j]:g} in {name}" + (f" (and in {n_bad - 1} more of rows {row0}-{row0 + len(X) - 1})" if n_bad > 1 else "")
                            + "; a damaged table or angles in degrees: re-ingest it (ingest quarantines such rows) or convert it to rad")


def runs(pos: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges [a, b) of ``pos`` where positions are consecutive."""
    if not len(pos):
        return []
    cut = np.flatnonzero(np.diff(pos) != 1) + 1
    starts = np.concatenate([[0], cut])
    ends = np.concatenate([cut, [len(pos)]])
    return list(zip(starts.tolist(), ends.tolist()))


class _NoBar:
    def advance(self, n: int = 1) -> None:
        pass


@contextmanager
def _no_progress(label: str, total: int):
    yield _NoBar()


# progress(label, total) -> context manager whose value has .advance(n); the CLI passes its progress bars
Progress = Callable[[str, int], ContextManager]
no_progress: Progress = _no_progress
