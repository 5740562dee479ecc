"""The pieces of ``fit retarget``: the input table read and solved piece by piece, in bounded memory.

``plan`` scans only the id columns of the input (``subject, session, trial, frame, sample``; for fingertips also
the tip columns and ``open_hand``) batch by batch and finds each recording's rows: runs of rows in the files
(``file, first row, end row``).  A task is consecutive short recordings of one subject (up to ``PIECE_ROWS``
rows: one piece, one batched solve) or one longer recording (its rows in table order: the order ``sort_frames``
gives the whole table); ``run_task`` reads the latter ``PIECE_ROWS`` rows at a time (``io.RowReader``), solves each
piece with the stage (``stages/retarget_table.retarget_piece``), the next piece of the recording continuing
from the state of the one before (warm starts, step regulariser, low-pass, DexPilot projection), and writes
each piece as a part file into the staging area, returning only the small per-piece info.  The recordings are
independent: with ``--jobs`` they run in parallel; the parts are then copied in table order into the one table
file ``retarget/<robot>.parquet`` (``io.write_parts_as_file``), so the table is the same whatever ``--jobs``.

A recording whose rows are not stored in frame order is read whole and sorted in memory: memory is then bounded
by the largest such recording, not by the table.  A CSV input is first converted to Parquet batch by batch
(``io.csv_to_parquet``, by the command) and then streamed the same way.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from . import io

# rows per piece: a multiple of the solver's coarse warm-start stride (256) and of the step regulariser's chunk
# (512 by default), so pieces cut a recording where the solver's own batches are cut anyway
PIECE_ROWS = 8192
SCAN_ROWS = 1 << 16
IDS = ("subject", "session", "trial")
ORDER = ("frame", "sample")
PARTS_DIR = "retarget-pieces"


def _nan_last(key: tuple) -> tuple:
    """Sort key of a recording's ids as pandas sorts them: missing values last."""
    import math

    return tuple((v is None or (isinstance(v, float) and math.isnan(v)), v if v is not None else "") for v in key)


def table_columns(root: Path) -> list[str]:
    """Column names of a table (a file or a directory of parts), hive partition columns included."""
    files = io.table_files(root)
    if not files:
        return []
    return list(dict.fromkeys(io.read_schema(files[0]).names + io.partition_keys(root, files)))


def row_places(root: Path, files: list[Path], shown: str | None, csv: bool) -> dict[str, Any]:
    """How the errors name a row of the table's files: ``csv``: the CSV file a single converted file came from, by
    line (the header is line 1); else each file as the user named it (``shown``, or ``shown/<part>`` of a directory)
    and the row's 0-based index in that file."""
    root = Path(root)
    if shown is None:
        names = [str(f) for f in files]
    elif root.is_file() or csv:
        names = [shown for _ in files]
    else:
        names = [f"{shown}/{Path(f).relative_to(root).as_posix()}" for f in files]
    return {"files": names, "csv": bool(csv)}


def place(places: dict[str, Any], fi: int, row: int) -> str:
    """Row ``row`` (0-based, in the file) of file ``fi`` as the errors name it."""
    f = places["files"][fi]
    return f"{f}:{row + 2}" if places["csv"] else f"{f}, row index {row}"


def plan(path: Path, tips: bool, piece_rows: int | None = None, *, shown: str | None = None,
         csv: bool = False) -> dict[str, Any]:
    """The recordings of the table at ``path`` (in table order) with the runs of rows that hold them, and, for a
    fingertips / keypoints table, the facts of the whole table a piece cannot see: which fingers have data, the
    open-hand rows.  A fingertips table's values are checked here, batch by batch in the files' order, so an error
    names the file's own line (``csv``: ``path`` was converted from the CSV file ``shown``) or row
    (``retarget_table.check_tip_rows``); so are the frames of each recording, unique where the rows are stored in
    frame order (neighbours in a batch and across the recording's runs; a recording stored out of order is checked
    when ``_pieces`` reads it whole)."""
    import numpy as np
    import pyarrow as pa

    from handpipe.schemas import arrays
    from handpipe.stages import retarget as rt
    from handpipe.stages import retarget_table as rtt

    piece_rows = piece_rows or PIECE_ROWS
    root = io.pinned_path(path)
    files = io.table_files(root)
    places = row_places(root, files, shown, csv)
    cols = table_columns(root)
    ids = [c for c in IDS if c in cols]
    order = [c for c in ORDER if c in cols]
    tip_cols = [f"{f}_tip_{a}" for f in rt.tip_columns(cols) for a in "xyz"] if tips else []
    extra = (["open_hand"] if tips and "open_hand" in cols else [])
    extra += [f"wrist_{a}" for a in "xyz"] if tips and all(f"wrist_{a}" in cols for a in "xyz") else []   # (keypoints)
    runs: list[list] = []     # [file, first row, end row, key, first order value, last order value, sorted]
    present = {c: False for c in tip_cols}
    big = 0.0
    open_rows: list[pa.Table] = []
    for fi, f in enumerate(files):
        off = 0
        for b in io.scan_batches(root, ids + order + tip_cols + extra, SCAN_ROWS, [f]):
            n = b.num_rows
            if not n:
                continue
            if tips:
                rtt.check_tip_rows(b, lambda i, fi=fi, off=off: place(places, fi, off + i))
            change = np.zeros(max(n - 1, 0), bool)
            for c in ids:
                if c in b.schema.names:
                    idx = np.nan_to_num(arrays.to_numpy(arrays.compute("dictionary_encode", b.column(c)).indices), nan=-1)
                    change |= idx[1:] != idx[:-1]
            ov = [arrays.to_numpy(b.column(c)).astype(float) if c in b.schema.names else np.zeros(n)
                  for c in order] or [np.zeros(n)]
            fr, sa = ov[0], (ov[1] if len(ov) > 1 else np.zeros(n))
            if tips and n > 1:   # the same frame twice in a row of one recording
                k = np.flatnonzero(~change & (fr[1:] == fr[:-1]))
                if k.size:
                    t = pa.Table.from_batches([b])
                    raise rtt.duplicate_error(t, int(k[0]), int(k[0]) + 1, lambda i, fi=fi, off=off: place(places, fi, off + i))
            ok = (fr[1:] > fr[:-1]) | ((fr[1:] == fr[:-1]) & (sa[1:] >= sa[:-1]))
            starts = np.r_[0, np.flatnonzero(change) + 1]
            bad = np.add.reduceat(np.r_[~ok & ~change, False].astype(np.int64), starts) > 0 if n > 1 else np.zeros(1, bool)
            bad |= ~np.isfinite(fr[starts]) | ~np.isfinite(sa[starts])
            ends = np.r_[starts[1:], n]
            for s, e, bd in zip(starts.tolist(), ends.tolist(), bad.tolist()):
                key = tuple(b.column(c)[s].as_py() if c in b.schema.names else None for c in ids)
                first, last = (fr[s], sa[s]), (fr[e - 1], sa[e - 1])
                prev = runs[-1] if runs else None
                if prev and prev[0] == fi and prev[2] == off + s and prev[3] == key and prev[6] and not bd and prev[5] <= first:
                    prev[2], prev[5] = off + e, last
                else:
                    runs.append([fi, off + s, off + e, key, first, last, not bd])
            for c in tip_cols:
                if c not in b.schema.names:
                    continue
                a = b.column(c)
                if not pa_is_number(a.type):   # not numbers: the piece's check_fingertips says where
                    present[c] = present[c] or a.null_count < n
                    continue
                v = arrays.to_numpy(a).astype(float)
                present[c] = present[c] or bool((~np.isnan(v)).any())
                if (~np.isnan(v)).any():
                    big = max(big, float(np.nanmax(np.abs(v))))
            if "open_hand" in extra:
                oh = b.column("open_hand")
                if pa.types.is_dictionary(oh.type):
                    oh = arrays.cast(oh, oh.type.value_type)
                v = arrays.to_numpy(oh if pa.types.is_boolean(oh.type) else arrays.cast(oh, pa.float64()))
                sel = np.flatnonzero(v == True if v.dtype == object else np.nan_to_num(v.astype(float)) != 0)  # noqa: E712 (None: not open)
                if sel.size:
                    open_rows.append(pa.Table.from_batches([b.take(arrays.from_numpy(sel))]))
            off += n
    recs: dict[tuple, list] = {}
    for r in runs:
        recs.setdefault(r[3], []).append(r)
    out = []
    row0 = 0
    for key in sorted(recs, key=_nan_last):
        rr = recs[key]
        for a, b in zip(rr[:-1], rr[1:]) if tips else ():
            if a[5][0] == b[4][0]:   # a run of the recording ends on the frame the next one starts with
                _run_duplicate(root, files, cols, places, (a[0], a[2] - 1), (b[0], b[1]))
        streamable = all(r[6] for r in rr) and all(a[5] <= b[4] for a, b in zip(rr[:-1], rr[1:]))
        n = sum(r[2] - r[1] for r in rr)
        out.append({"key": key, "runs": [(r[0], r[1], r[2]) for r in rr], "n": n, "row0": row0, "streamable": streamable})
        row0 += n
    tasks = group_recordings(out, piece_rows)
    open_df = None
    if open_rows:   # the only pandas of a fingertips input: open-hand rows, for the finger lengths (few rows)
        from handpipe.stages.retarget_table import sort_frames

        open_df = sort_frames(pa.concat_tables(open_rows, promote_options="permissive")).to_pandas()
    return {"root": root, "files": files, "columns": cols, "tasks": tasks, "rows": row0, "big": big,
            "tip_present": present, "open_hand": open_df, "places": places}


def _run_duplicate(root: Path, files: list[Path], cols: list[str], places: dict[str, Any], a: tuple[int, int],
                   b: tuple[int, int]) -> None:
    """Raise the duplicate error of row ``a`` and row ``b`` (file index, row in the file)."""
    import pyarrow as pa

    from handpipe.stages import retarget_table as rtt

    reader = io.RowReader(root, files, [c for c in (*IDS, *ORDER) if c in cols], SCAN_ROWS)
    t = pa.concat_tables([reader.read(a[0], a[1], a[1] + 1), reader.read(b[0], b[1], b[1] + 1)], promote_options="permissive")
    reader.close()
    raise rtt.duplicate_error(t, 0, 1, lambda i: place(places, *(a, b)[i]))


def pa_is_number(t) -> bool:
    import pyarrow as pa

    return pa.types.is_integer(t) or pa.types.is_floating(t)


def group_recordings(recs: list[dict[str, Any]], piece_rows: int) -> list[dict[str, Any]]:
    """Tasks from recordings in table order: consecutive short recordings of one subject together (one batched
    solve, as the whole table would be solved) up to ``piece_rows`` rows; a longer recording alone, in pieces."""
    tasks: list[dict[str, Any]] = []
    for r in recs:
        t = tasks[-1] if tasks else None
        if (t is not None and r["n"] <= piece_rows and t["n"] + r["n"] <= piece_rows and t["recs"][0]["n"] <= piece_rows
                and t["recs"][0]["key"][:1] == r["key"][:1]):
            t["recs"].append(r)
            t["n"] += r["n"]
        else:
            tasks.append({"index": len(tasks), "recs": [r], "n": r["n"], "row0": r["row0"], "piece_rows": piece_rows})
    return tasks


def _pieces(task: dict[str, Any], reader: io.RowReader, conform: Callable) -> Any:
    """(first row within the recording, piece as a pyarrow Table) in order."""
    import pyarrow as pa

    from handpipe.stages.retarget_table import sort_frames

    step = task["piece_rows"]
    recs = task["recs"]

    def whole(rec):
        t = pa.concat_tables([reader.read(*r) for r in rec["runs"]], promote_options="permissive")
        if not rec["streamable"] and task.get("places") is not None:
            _check_unique(t, rec["runs"], task["places"])
        return conform(t)
    if len(recs) > 1 or task["n"] <= step:   # whole short recordings: one piece
        yield 0, _concat([whole(r) for r in recs])
        return
    rec = recs[0]
    if not rec["streamable"]:   # not in frame order in the files: read whole, sorted
        df = sort_frames(whole(rec))
        for a in range(0, max(len(df), 1), step):
            yield a, _rows(df, a, step)
        return
    # the recording's rows [a, a + step) from its runs (consecutive in table order)
    bounds = []
    at = 0
    for fi, s, e in rec["runs"]:
        bounds.append((at, at + e - s, fi, s))
        at += e - s
    for a in range(0, max(rec["n"], 1), step):
        b = min(a + step, rec["n"])
        tabs = [reader.read(fi, s + max(a, lo) - lo, s + min(b, hi) - lo) for lo, hi, fi, s in bounds if lo < b and hi > a]
        tabs = [t for t in tabs if t is not None]
        yield a, conform(pa.concat_tables(tabs, promote_options="permissive") if tabs else None)


def _check_unique(t: Any, runs: list, places: dict[str, Any]) -> None:
    """A recording stored out of frame order, read whole: each frame once (the plan saw only neighbours)."""
    import numpy as np

    from handpipe.stages import retarget_table as rtt

    dup = rtt.first_duplicate(t)
    if dup is None:
        return
    fis = np.concatenate([np.full(e - s, fi) for fi, s, e in runs])
    rows = np.concatenate([np.arange(s, e) for fi, s, e in runs])
    raise rtt.duplicate_error(t, *dup, lambda i: place(places, int(fis[i]), int(rows[i])))


def _concat(parts: list) -> Any:
    """Pieces read one after another as one (pyarrow Tables, or the glove path's DataFrames)."""
    if len(parts) == 1:
        return parts[0]
    if hasattr(parts[0], "column_names"):
        import pyarrow as pa

        return pa.concat_tables(parts, promote_options="permissive")
    import pandas as pd

    return pd.concat(parts, ignore_index=True)


def _rows(df: Any, a: int, n: int) -> Any:
    """Rows [a, a + n) of a pyarrow Table or a DataFrame."""
    return df.slice(a, n) if hasattr(df, "column_names") else df.iloc[a:a + n].reset_index(drop=True)


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """One recording, piece after piece: each piece's rows written as a part file; returns the parts and the
    merged info (module level: pickled to worker processes)."""
    from handpipe.schemas import schema_from_arrow
    from handpipe.stages.retarget_table import merge_info, retarget_piece

    src = task["source"]
    _check_readable(src, {fi for r in task["recs"] for fi, _, _ in r["runs"]})
    reader = io.RowReader(src["root"], src["files"], src["columns"], SCAN_ROWS)
    schema = schema_from_arrow(io._stored_schema(Path(src["root"])))

    glove = task["setup"].glove

    def conform(t):
        if t is None:
            raise RuntimeError("retarget: a piece without rows")
        if glove:   # the glove path's stage works on DataFrames (the human24 joint columns)
            return io._conformed(t.to_pandas(), schema, Path(src["root"]), True)
        return io.arrow_conformed(t, schema, Path(src["root"]))

    carry = None
    infos, parts = [], []
    progress = task.get("progress")
    for j, (a, df) in enumerate(_pieces(task, reader, conform)):
        table, info = retarget_piece(task["setup"], df, carry=carry, row0=task["row0"] + a, progress=progress)
        carry = info.pop("carry")
        p = Path(task["parts_dir"]) / f"part-{task['index']:06d}-{j:05d}.parquet"
        io.write_part(p, table, "retarget")
        parts.append(str(p))
        infos.append(info)
        del table, df
    reader.close()
    return {"index": task["index"], "parts": parts, "info": merge_info(infos), "frames": task["n"]}


def _check_readable(src: dict[str, Any], files: set[int]) -> None:
    """The input files of a task, as the worker that runs it sees them: one that it cannot open is one line naming it
    (the command saw it; a cluster worker on another host sees only what a shared filesystem gives it)."""
    import os

    from .errors import InputError

    for fi in sorted(files):
        f = Path(src["files"][fi])
        if not os.access(f, os.R_OK):
            import socket

            raise InputError.at(f, None, f"a file of the input table {src.get('shown') or src['root']} that every worker can "
                                "read (inputs and dataset on a shared filesystem, see docs/cluster.md)",
                                f"no readable file there on worker host {socket.gethostname()}")


def summary_reader(path: Path, columns: list[str]) -> Callable:
    """``read()`` for ``retarget_summary_batches``: the table file's columns, batch by batch, on every call."""
    import pyarrow.parquet as pq

    from handpipe.schemas import arrays

    def read():
        # the one table file this run wrote, row group by row group (no read-ahead: a dataset scan buffers batches)
        pf = pq.ParquetFile(path, pre_buffer=False, buffer_size=1 << 20)
        for b in pf.iter_batches(batch_size=SCAN_ROWS, columns=columns, use_threads=False):
            yield {c: arrays.to_numpy(b.column(c)) for c in columns}
    return read
