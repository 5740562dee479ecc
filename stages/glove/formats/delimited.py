"""Generic delimited text: comma, tab, semicolon or whitespace; with or without a header; LF, CRLF or CR
line ends; ``#``/``%``/``//`` comments; time from a time column or ``rate``.  Reader and writer."""
from __future__ import annotations

import io
from pathlib import Path
from typing import Sequence

import numpy as np

from handpipe.schemas.errors import InputError

from .records import BadRow, RawRecording, _content, _split_lines

_COMMENT_PREFIXES = (b"#", b"%", b"//", b";")
_TIME_NAMES = ("t", "time", "time_s", "timestamp", "seconds", "sec", "t_s", "time_sec")
_LABEL_NAMES = ("grasp", "object", "phase")


def _sniff_delimiter(lines: Sequence[bytes]) -> bytes | None:
    """Comma, tab, semicolon (consistent count per line) or None for whitespace."""
    from collections import Counter

    for d in (b",", b"\t", b";", b"|"):
        c = Counter(ln.count(d) for ln in lines)
        k, m = c.most_common(1)[0]
        if k > 0 and m >= 0.8 * len(lines):   # tolerate a few malformed lines
            return d
    for d in (b",", b"\t", b";", b"|"):   # on most lines, in varying counts: a ragged file, reported by the reader
        if sum(d in ln for ln in lines) >= 0.8 * len(lines):
            return d
    return None


def _is_number(tok: bytes) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def read_delimited(path: Path | str, *, rate: float | None = None, time_column: str | int | None = None,
                   units: str = "rad") -> RawRecording:
    """Generic delimited text; one row per frame.  Time from a time column, else ``rate`` (Hz)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError.at(path, None, "a readable file", f"{type(e).__name__}: {e}") from e
    all_lines = _split_lines(data)
    idx = [i for i, ln in enumerate(all_lines) if ln.strip() and not ln.lstrip().startswith(_COMMENT_PREFIXES)]
    if not idx:
        raise InputError.at(path, None, "delimited data rows", "an empty file (no data lines)")
    sample = [all_lines[i].strip() for i in idx[:50]]
    delim = _sniff_delimiter(sample[1:] or sample)

    def split(ln: bytes) -> list[bytes]:
        return [t.strip() for t in ln.strip().split(delim)] if delim else ln.split()

    first = split(all_lines[idx[0]])
    # the field count of the file: the most common one of the first lines (not the first line's: a damaged first
    # line is quarantined like any other); a first line that is not numeric and has that count is a header
    from collections import Counter

    head_counts = Counter(len(split(all_lines[i])) for i in idx[1:50])
    ncols_data, seen = head_counts.most_common(1)[0] if head_counts else (len(first), 1)
    n_head = sum(head_counts.values())
    if n_head >= 4 and seen * 2 <= n_head:
        found = ", ".join(f"{k} fields on {c} line(s)" for k, c in head_counts.most_common(3))
        raise InputError.at(path, idx[0] + 1, f"the same number of fields on most of the first {n_head} data lines", found,
                            "a damaged or non-glove file; check the delimiter or give `format`", param="format")
    header: list[str] | None = None
    if not all(_is_number(t) for t in first) and len(first) == ncols_data:
        header = [t.decode("utf-8", "replace").strip().strip('"') for t in first]
        idx = idx[1:]
        if not idx:
            raise InputError.at(path, None, "data rows after the header", "none")
    ncols = len(header) if header else ncols_data
    # which columns are time / labels / channels
    tcol: int | None = None
    label_cols: dict[str, int] = {}
    if header:
        low = [h.lower() for h in header]
        for k in _LABEL_NAMES:
            if k in low:
                label_cols[k] = low.index(k)
        if time_column is not None:
            if isinstance(time_column, int) or str(time_column).isdigit():
                tcol = int(time_column)
            elif str(time_column).lower() in low:
                tcol = low.index(str(time_column).lower())
            else:
                raise InputError.at(path, idx[0], f"a time column named {time_column!r} in the header", f"columns {header}")
        else:
            tcol = next((low.index(n) for n in _TIME_NAMES if n in low), None)
        for skip in ("frame", "index", "sample", "subject", "session", "trial", "switch"):
            if skip in low:
                label_cols.setdefault("_" + skip, low.index(skip))
    elif time_column is not None:
        tcol = int(time_column)
    str_cols = set(label_cols.values())
    num_cols = [c for c in range(ncols) if c not in str_cols]
    # per-line field counts (vectorised enough: one C call per line)
    data_lines = [all_lines[i] for i in idx]
    if delim:
        counts = np.fromiter((ln.count(delim) + 1 for ln in data_lines), dtype=np.int64, count=len(data_lines))
    else:
        counts = np.fromiter((len(ln.split()) for ln in data_lines), dtype=np.int64, count=len(data_lines))
    line_no = np.asarray(idx, dtype=np.int64) + 1
    good = counts == ncols
    bad = [BadRow(int(line_no[i]), f"expected {ncols} fields, found {int(counts[i])}", _content(data_lines[i]))
           for i in np.flatnonzero(~good)]
    keep = np.flatnonzero(good)
    vals = np.empty((len(keep), len(num_cols)), dtype=np.float64)
    labels_raw: dict[str, list] = {k: [] for k in label_cols}
    parsed = False
    if not label_cols and len(keep):
        try:
            import pandas as pd

            blob = b"\n".join(data_lines[i] for i in keep)
            df = pd.read_csv(io.BytesIO(blob), sep=(delim.decode() if delim else r"\s+"), header=None,
                             dtype=np.float64, engine="c", skipinitialspace=True, na_filter=True)
            if df.shape == (len(keep), ncols):
                vals = df.to_numpy()[:, num_cols]
                parsed = True
        except (ValueError, TypeError):
            parsed = False
    if not parsed:
        ok = np.ones(len(keep), dtype=bool)
        for r, i in enumerate(keep):
            toks = split(data_lines[i])
            for j, c in enumerate(num_cols):
                try:
                    vals[r, j] = float(toks[c])
                except ValueError:
                    name = header[c] if header else f"{c + 1}"
                    bad.append(BadRow(int(line_no[i]), f"expected a number in column {name}, found {toks[c].decode('latin-1')!r}",
                                      _content(data_lines[i])))
                    ok[r] = False
                    break
            if ok[r]:
                for k, c in label_cols.items():
                    s = toks[c].decode("utf-8", "replace").strip().strip('"')
                    labels_raw[k].append(s if s else None)
        vals = vals[ok]
        keep = keep[ok]
    frame_all = np.arange(len(idx), dtype=np.int64)
    t = None
    ch_cols = list(range(len(num_cols)))
    if tcol is not None:
        if tcol in str_cols or not 0 <= tcol < ncols:
            raise InputError.at(path, idx[0], f"a numeric time column (0..{ncols - 1})", f"{time_column!r}")
        j = num_cols.index(tcol)
        t = vals[:, j].copy()
        ch_cols.remove(j)
    names = [header[num_cols[j]] for j in ch_cols] if header else None
    rec = RawRecording(str(path), "csv", np.ascontiguousarray(vals[:, ch_cols]), line_no[keep], frame_all[keep], t, units,
                       sorted(bad, key=lambda b: b.line), len(idx),
                       labels={k: np.array(v, dtype=object) for k, v in labels_raw.items() if not k.startswith("_")},
                       channel_names=names, meta={"rate_hz": rate, "header": header})
    if t is not None and len(t):
        rec.meta["t0"] = float(t[np.isfinite(t)][0]) if np.isfinite(t).any() else 0.0
    return rec


def write_delimited(path: Path | str, values: np.ndarray, *, t: np.ndarray | None = None,
                    names: Sequence[str] | None = None, delimiter: str = ",", line_end: str = "\n",
                    comment: str | None = None) -> None:
    """Write a delimited text recording (used by tests and the simulator)."""
    v = np.asarray(values, dtype=np.float64)
    cols = [v[:, j] for j in range(v.shape[1])]
    hdr = list(names) if names is not None else None
    if t is not None:
        cols = [np.asarray(t, dtype=np.float64)] + cols
        if hdr is not None:
            hdr = ["t"] + hdr
    lines = []
    if comment:
        lines.append(f"# {comment}")
    if hdr is not None:
        lines.append(delimiter.join(hdr))
    m = np.column_stack(cols)
    lines += [delimiter.join(f"{x:.6f}" for x in row) for row in m]
    Path(path).write_bytes((line_end.join(lines) + line_end).encode())
