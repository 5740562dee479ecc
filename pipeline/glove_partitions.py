"""The partition tasks of ``ingest glove``: each reads one file (or one byte range of a big GraspDB
file), ingests it and writes its own Parquet parts into the stage's staging area, returning only small
metadata.  The coordinator (``ingest``) never holds the glove tables.

What the rows before a chunk decide (its first line and data row, the file's first timestamp and first
valid row, the latest valid timestamp before it, the auto-detected layout of the whole recording, the
union of sensor columns of the whole table) is guessed up front (``formats.graspdb_chunks``); every task
reports the true values of its own rows, and the few tasks whose guess was wrong run again with the
exact values.  So the tables are the same, row for row and byte for byte, however the work is split or
scheduled: part ``i`` of a table is written by partition ``i`` only, and a retried task rewrites the
same file (temp + rename).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from handpipe.schemas import load_table_schema

from . import io
from .errors import InputError
from .paths import source_key

if TYPE_CHECKING:  # for annotations only: the modules are imported inside the functions that use them
    import pyarrow as pa

TABLES = ("glove_sensors", "glove")
_MAX_ROUNDS = 4
_STATE_KEYS = ("layout", "line0", "data0", "tick0", "tick_fk", "prefmax")


def plan(found: list[tuple[Path, str, Path]], opts: dict[str, Any], auto_format: bool, chunk_bytes: int) -> list[dict[str, Any]]:
    """One task per file; GraspDB files larger than ``chunk_bytes`` get one task per byte range."""
    from handpipe.stages.glove import formats as fmt
    from handpipe.stages.glove import sources

    tasks: list[dict[str, Any]] = []
    for fi, (p, f, r) in enumerate(found):
        # sidecars are read here, with the paths as given (what the tables record); workers only load files
        base = {"path": str(p), "format": f, "root": str(r), "options": opts, "auto_format": auto_format, "file": fi,
                "cwd": os.getcwd(), "side": sources.sidecar_settings(p, r, opts)}
        chunks = None
        side = base["side"]
        fs = sources.resolve_format(f, side, auto_format)
        try:
            if fs == "graspdb" and chunk_bytes > 0 and p.stat().st_size > chunk_bytes:
                chunks = fmt.graspdb_chunks(p, chunk_bytes)
            elif fs == "serial" and chunk_bytes > 0 and p.stat().st_size > chunk_bytes:
                sc = fmt.serial_chunks(p, sources.serial_sensors(opts, side), chunk_bytes)
                if sc:   # records are independent: a chunk needs no state (broken records: see ingest())
                    for k, (a, b) in enumerate(sc[1]):
                        tasks.append({**base, "chunk": (k, a, b), "state": {}, "serial": True})
                    continue
        except OSError as e:
            raise InputError.at(p, None, "a readable file", f"{type(e).__name__}: {e.strerror or e}") from e
        if not chunks or len(chunks) < 2:
            tasks.append({**base, "chunk": None, "state": {}})
            continue
        for k, c in enumerate(chunks):
            st = {key: c[key] for key in ("line0", "data0", "tick0", "tick_fk", "prefmax")}
            st["layout"] = None
            tasks.append({**base, "chunk": (k, c["start"], c["end"]), "state": st})
    for i, t in enumerate(tasks):
        t["index"] = i
    return tasks


def _t(tick: int | None, tick0: int | None) -> float | None:
    """A timestamp as the whole-file reader computes it: (ticks - first ticks) as float64 * 1e-5."""
    import numpy as np

    if tick is None or tick0 is None:
        return None
    return float((np.array([tick - tick0], dtype=np.int64)).astype(np.float64)[0] * 1e-5)


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """Partition task (module level: pickled to worker processes or Dask workers)."""
    from .executors import keep_freed_memory

    keep_freed_memory()
    try:
        return _run_task(task)
    except OSError as e:  # unreadable input or unwritable staging area: one line naming the path
        raise InputError.at(e.filename or task["path"], None, "a readable file (and a writable dataset) on every worker",
                            f"{type(e).__name__}: {e.strerror or e}") from None


def _run_task(task: dict[str, Any]) -> dict[str, Any]:
    # a worker's working directory is not the command's: open by absolute path, record the path as given
    import numpy as np
    import pyarrow as pa

    from handpipe.stages.glove import annotations as ann
    from handpipe.stages.glove import formats as fmt
    from handpipe.stages.glove import sources
    from handpipe.stages.glove.ingest import dip_evidence, dips_are_estimates_merged, finite_slots, ingest_recording

    shown, cwd = task["path"], Path(task["cwd"])
    path, f, o = cwd / shown, task["format"], task["options"]
    st, chunk, ctx = task["state"], task["chunk"], task["ctx"]
    if not os.access(path, os.R_OK):   # the command saw it: this worker does not share its filesystem
        import socket

        raise InputError.at(path, None, "an input file that every worker can read (inputs and dataset on a shared "
                            "filesystem, see docs/cluster.md)", f"no readable file there on worker host {socket.gethostname()}")

    def as_given(p: Any) -> str | None:
        if p is None or Path(shown).is_absolute():
            return None if p is None else str(p)
        try:
            return os.path.relpath(p, cwd)
        except ValueError:
            return str(p)

    shown_side = task["side"]
    side = {k: (str(cwd / v) if k in ("calibration", "_trials", "_path") and isinstance(v, str) else v) for k, v in shown_side.items()}
    f = sources.resolve_format(f, side, task["auto_format"])
    chunked = chunk is not None and f == "graspdb"
    if task.get("skip"):   # a chunk of a serial capture that is read in one piece by its first chunk's task
        return {"index": task["index"], "file": task["file"], "chunk": chunk, "state": st, "columns": {t: [] for t in TABLES},
                "columns_used": {}, "recordings": [], "rows_written": {}, "part_hashes": {}, "broken": False}
    serial_chunk = chunk is not None and f == "serial" and task.get("serial")
    if serial_chunk:
        recs = sources.read_recordings(path, f, o, side, records=(chunk[1], chunk[2]))
    elif chunked:
        recs = sources.read_recordings(path, f, o, side, byte_range=(chunk[1], chunk[2]), line0=st["line0"],
                                       data0=st["data0"], tick0=st["tick0"])
    else:
        recs = sources.read_recordings(path, f, o, side, progress=task.get("progress"))
    intervals_file, intervals = sources.interval_annotations(path, o)
    out_recs, frames = [], {t: [] for t in TABLES}
    for ri, rec in enumerate(recs):
        if rec.source == str(path):
            rec.source = shown
        lay = st.get("layout") if chunked else None
        evidence = None
        if chunked and (o["layout"] or side.get("layout") or "auto") == "auto" and rec.values.shape[1] == fmt.N_SLOTS:
            evidence = dip_evidence(finite_slots(rec))   # for the whole recording's layout; and this chunk's own verdict:
            lay = lay or ("cyberglove18" if dips_are_estimates_merged([evidence]) else "cyberglove22")
        s = sources.recording_settings(rec, path, f, side, o, layout=lay)
        kw: dict[str, Any] = {}
        stats: dict[str, Any] = {}
        if chunked:
            t_floor = _t(st["prefmax"], st["tick0"])
            kw = {"t_floor": -np.inf if t_floor is None else t_floor, "t_origin": _t(st["tick_fk"], st["tick0"]) or 0.0}
            ticks = rec.meta["ticks"]
            stats = {"n_lines": rec.meta["n_lines"], "n_rows": rec.n_rows, "first_tick": int(ticks[0]) if len(ticks) else None,
                     "layout": s.layout.name}
            if evidence is not None:
                stats["evidence"] = evidence
        res = ingest_recording(rec, layout=s.layout, calibration=s.calibration, mapping=s.mapping, subject=s.subject,
                               session=s.session, trial=s.trial, rate=s.rate, intervals=intervals, labels=s.labels, **kw)
        if serial_chunk:   # no state: t = frame / rate; the merge needs the first and last kept t
            t = res.glove_table.column("t")
            stats = {"serial": True, "t_first": float(t[0].as_py()) if len(t) else None,
                     "t_last": float(t[-1].as_py()) if len(t) else None}
        if chunked:
            ticks = rec.meta["ticks"]
            stats.update({"first_valid_tick": None if res.info["first_valid"] is None else int(ticks[res.info["first_valid"]]),
                          "latest_valid_tick": None if res.info["latest_valid"] is None else int(ticks[res.info["latest_valid"]]),
                          "t_first": res.info["t_first"], "t_last": res.info["t_last"],
                          "dt_values": res.info["dt_values"], "dt_counts": res.info["dt_counts"]})
        info = {k: v for k, v in res.info.items() if k not in ("first_valid", "latest_valid", "t_first", "t_last", "dt_values", "dt_counts")}
        info.update({"file": shown, "format": f, "trial": s.trial, "subject": s.subject, "session": s.session,
                     "rows": res.n_rows, "quarantined": res.n_bad,
                     "calibration_file": s.calibration_file if o["calibration"] or s.calibration_file is None else shown_side["calibration"],
                     "annotations": (str(intervals_file) if o["annotations"] else as_given(intervals_file)) if intervals_file else None})
        out_recs.append({"rec": ri, "info": info, "stats": stats, "n_rows": res.n_rows, "n_bad": res.n_bad,
                         "quarantine": [q if q is not None and len(q) else None for q in res.quarantine_groups],
                         # the annotation file's extent and overlaps: warnings once the recording's length is known
                         "intervals": {"file": info["annotations"], "last_end": max(b for _, b, _ in intervals),
                                       "overlaps": ann.interval_overlaps(intervals)} if intervals else None})
        if res.glove_table.num_rows:
            frames["glove_sensors"].append((s.subject, s.session, res.sensors_table))
            frames["glove"].append((s.subject, s.session, res.glove_table))
    columns = {t: list(dict.fromkeys(c for _, _, tb in frames[t] for c in tb.column_names)) for t in TABLES}
    want = task.get("columns") or {}
    written: dict[str, int] = {}
    hashes: dict[str, dict[str, str]] = {}
    for t in TABLES:
        if not frames[t]:
            continue
        cols = want.get(t) or columns[t]
        schema = load_table_schema(t)
        keys = [c for c in schema.partition_by if c in cols]
        # the partition columns are constant per recording: group recordings, not rows (in key order, as a sort would)
        groups: dict[tuple, list] = {}
        for subj, sess, tb in frames[t]:
            vals = {"subject": subj, "session": sess}
            groups.setdefault(tuple(str(vals[k]) for k in keys), []).append(tb)
        for key in sorted(groups):
            tbs = [_with_columns(tb, cols) for tb in groups[key]]
            piece = tbs[0] if len(tbs) == 1 else pa.concat_tables(tbs)
            path = ctx.part_path(t, task["index"], dict(zip(keys, key)))
            rows, digest = io.write_part(path, piece, schema, digest=True)
            written[t] = written.get(t, 0) + rows
            hashes.setdefault(t, {})[path.relative_to(ctx.table_root(t)).as_posix()] = digest
    broken = bool(serial_chunk and any(r.bad or r.n_rows != chunk[2] - chunk[1] for r in recs))
    return {"index": task["index"], "file": task["file"], "chunk": chunk, "state": st, "columns": columns, "broken": broken,
            "columns_used": {t: (want.get(t) or columns[t]) for t in TABLES if frames[t]}, "recordings": out_recs,
            "rows_written": written, "part_hashes": hashes}


def _with_columns(tb: pa.Table, cols: list[str]) -> pa.Table:
    """``tb`` with exactly the columns ``cols`` of the whole table, in that order (a glove with fewer sensors: nulls)."""
    import pyarrow as pa

    if tb.column_names == cols:
        return tb
    return pa.Table.from_arrays([tb.column(c) if c in tb.column_names else pa.nulls(tb.num_rows, pa.float64()) for c in cols], names=cols)


# ------------------------------------------------------------------ coordinator

def _exact_states(tasks: list[dict[str, Any]], results: list[dict[str, Any]]) -> dict[int, dict[str, Any]]:
    """The true state of every chunk task from the stats its file's chunks reported."""
    from handpipe.stages.glove.ingest import dips_are_estimates_merged

    exact: dict[int, dict[str, Any]] = {}
    by_file: dict[int, list[int]] = {}
    for i, t in enumerate(tasks):
        if t["chunk"] is not None and not t.get("serial") and results[i]["recordings"] and results[i]["recordings"][0]["stats"]:
            by_file.setdefault(t["file"], []).append(i)
    for idx in by_file.values():
        stats = [results[i]["recordings"][0]["stats"] for i in idx]
        layout = stats[0]["layout"]
        if all("evidence" in s for s in stats):
            layout = "cyberglove18" if dips_are_estimates_merged([s["evidence"] for s in stats]) else "cyberglove22"
        elif len({s["layout"] for s in stats}) > 1:
            layout = stats[0]["layout"]
        tick0 = next((s["first_tick"] for s in stats if s["first_tick"] is not None), None)
        tick_fk = next((s["first_valid_tick"] for s in stats if s["first_valid_tick"] is not None), None)
        line0, data0, prefmax = 1, 0, None
        for i, s in zip(idx, stats):
            exact[i] = {"layout": layout, "line0": line0, "data0": data0, "tick0": tick0, "tick_fk": tick_fk, "prefmax": prefmax}
            line0 += s["n_lines"]
            data0 += s["n_rows"]
            if s["latest_valid_tick"] is not None:
                prefmax = s["latest_valid_tick"] if prefmax is None else max(prefmax, s["latest_valid_tick"])
    return exact


def _union_columns(results: list[dict[str, Any]]) -> dict[str, list[str]]:
    return {t: list(dict.fromkeys(c for r in results for c in r["columns"].get(t, []))) for t in TABLES}


def _assumed_layout_ok(state: dict[str, Any], result: dict[str, Any], exact: dict[str, Any]) -> bool:
    """A chunk that auto-detected its layout is right when its own verdict is the whole recording's."""
    used = state.get("layout") or result["recordings"][0]["stats"].get("layout")
    return used == exact["layout"]


def ingest(tasks: list[dict[str, Any]], ex, progress: Callable[[int], None] | None = None, runner_mod=None) -> list[dict[str, Any]]:
    """Run the tasks on executor ``ex`` until every task ran with the true state; returns their results."""
    todo = list(range(len(tasks)))
    results: list[dict[str, Any] | None] = [None] * len(tasks)
    for _ in range(_MAX_ROUNDS):
        got = runner_mod.run_partitions(ex, run_task, [tasks[i] for i in todo], progress)
        for i, r in zip(todo, got):
            results[i] = r
        todo = _read_broken_serial_whole(tasks, results)
        exact = _exact_states(tasks, results)
        cols = _union_columns(results)
        for i, t in enumerate(tasks):
            r = results[i]
            if i in todo:
                continue
            st = dict(t["state"])
            need = False
            if i in exact:
                e = exact[i]
                if any(st.get(k) != e[k] for k in _STATE_KEYS if k != "layout") or not _assumed_layout_ok(st, r, e):
                    need = True
                t["state"] = e
            used = r["columns_used"]
            if any(used[k] != cols[k] for k in used):
                t["columns"] = cols
                need = True
            if need:
                todo.append(i)
        if not todo:
            return results  # type: ignore[return-value]
    raise RuntimeError("ingest glove: chunk states did not settle; run with --chunk-mb 0 (one task per file)")


def _read_broken_serial_whole(tasks: list[dict[str, Any]], results: list[dict[str, Any]]) -> list[int]:
    """A serial capture with a broken record is read in one piece (re-synchronising runs across chunk ends):
    its first chunk's task takes the whole file, the others write nothing; their parts are removed."""
    rerun = []
    broken = {t["file"] for t, r in zip(tasks, results) if r.get("broken")}
    for fi in sorted(broken):
        idx = [i for i, t in enumerate(tasks) if t["file"] == fi]
        ctx = tasks[idx[0]]["ctx"]
        for i in idx:
            for tb in TABLES:
                for f in ctx.table_root(tb).rglob(f"part-{i:05d}.parquet"):
                    f.unlink()
            tasks[i]["serial"] = False
            if i == idx[0]:
                tasks[i]["chunk"] = None
            else:
                tasks[i]["skip"] = True
            rerun.append(i)
    return rerun


def merge_recordings(tasks: list[dict[str, Any]], results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per recording (in file order): info, rows, bad rows and quarantine groups, chunks merged."""
    recs: list[dict[str, Any]] = []
    by_key: dict[tuple[int, int], dict[str, Any]] = {}
    for t, r in zip(tasks, results):
        for rr in r["recordings"]:
            key = (t["file"], rr["rec"])
            if key not in by_key:
                m = {"info": dict(rr["info"]), "n_rows": 0, "n_bad": 0, "quarantine": [[], [], [], []], "chunks": []}
                by_key[key] = m
                recs.append(m)
            m = by_key[key]
            d = rr["info"].get("looks_like_degrees")
            if d:   # over the chunks of a recording
                prev = m["info"].get("looks_like_degrees") if m["n_rows"] else None
                m["info"]["looks_like_degrees"] = {"rows": d["rows"] + (prev["rows"] if prev else 0),
                                                   "max": max(d["max"], prev["max"] if prev else 0.0)}
            m["n_rows"] += rr["n_rows"]
            m["n_bad"] += rr["n_bad"]
            if rr.get("intervals"):
                m["intervals"] = rr["intervals"]
            for g, q in enumerate(rr["quarantine"]):
                if q is not None:
                    m["quarantine"][g].append(q)
            if rr["stats"]:
                m["chunks"].append(rr)
    for m in recs:
        if not m["chunks"]:
            continue
        ch = m["chunks"]
        info = m["info"]
        if sum(c["n_rows"] for c in ch) == 0 and not ch[0]["stats"].get("serial"):
            raise InputError.at(info["file"], None, "GraspDB14 data lines", "none (only blank or comment lines)")
        frames = sum(c["info"]["frames"] for c in ch)
        info.update(frames=frames, rows=m["n_rows"], quarantined=m["n_bad"], layout=ch[0]["info"]["layout"],
                    estimated=ch[0]["info"]["estimated"])
        kept = [c["stats"] for c in ch if c["info"]["frames"]]
        info["duration_s"] = float(kept[-1]["t_last"] - kept[0]["t_first"]) if frames > 1 else 0.0
        if not ch[0]["stats"].get("serial"):   # serial: t = frame / rate, the rate is the chunks' own
            info["rate_hz"] = _merged_rate(kept) if frames > 1 else None
    return recs


def _merged_rate(kept: list[dict[str, Any]]) -> float | None:
    """1 / median step of the kept t's of the whole recording, from the chunks' step counts (exact)."""
    import numpy as np

    vals = [np.asarray(s["dt_values"], dtype=np.float64) for s in kept]
    cnts = [np.asarray(s["dt_counts"], dtype=np.int64) for s in kept]
    for a, b in zip(kept[:-1], kept[1:]):   # the step across each chunk boundary
        vals.append(np.array([b["t_first"] - a["t_last"]]))
        cnts.append(np.array([1]))
    v, inv = np.unique(np.concatenate(vals), return_inverse=True)
    c = np.bincount(inv, weights=np.concatenate(cnts)).astype(np.int64)
    n = int(c.sum())
    cum = np.cumsum(c)
    at = lambda k: v[int(np.searchsorted(cum, k, side="right"))]   # noqa: E731 - k-th smallest (0-based)
    med = at(n // 2) if n % 2 else float(np.mean(np.array([at(n // 2 - 1), at(n // 2)])))
    return float(1.0 / med) if med > 0 else None


def quarantine_table(recs: list[dict[str, Any]]) -> pa.Table:
    import pyarrow as pa

    from handpipe.stages.glove.ingest import quarantine_rows

    qs = [q for m in recs for g in m["quarantine"] for q in g]
    if not qs:
        return quarantine_rows([], [], [], [])
    q = pa.concat_tables(qs)
    src = q.column("source").to_pylist()
    keys = {s: source_key(s) for s in set(src)}   # the same key however the path was typed
    return quarantine_rows([keys[s] for s in src], q.column("line").to_numpy(), q.column("reason").to_pylist(),
                           q.column("content").to_pylist())


def layouts_check(name: str | None) -> None:
    from handpipe.stages.glove.layouts import load_layout

    if name:
        load_layout(name)
