"""Which glove format a file holds, from its content."""
from __future__ import annotations

import re
from pathlib import Path

from .delimited import _is_number
from .records import N_SLOTS
from .serial import detect_serial

_DETECT_LINES = 10   # lines looked at near the top of a text file


def _is_graspdb_line(ln: str) -> bool:
    toks = ln.split()
    return len(toks) == 7 + N_SLOTS and re.match(r"^\d{4}$", toks[0]) is not None and all(_is_number(t.encode()) for t in toks)


def detect_format(path: Path | str) -> str | None:
    """'graspdb', 'csv', 'serial', 'mat' from the file content (None: not a recording)."""
    path = Path(path)
    if path.suffix.lower() == ".mat":
        return "mat"
    with open(path, "rb") as f:
        head = f.read(4096)
    if not head:
        return None
    if head.startswith(b"MATLAB") or head[:8] == b"\x89HDF\r\n\x1a\n":
        return "mat"
    if detect_serial(path) is not None:
        return "serial"
    # a few undecodable bytes (a damaged line) must not hide a recording: the reader quarantines that line
    text = head.decode("utf-8", errors="replace")
    lines = [ln for ln in text.replace("\r\n", "\n").replace("\r", "\n").split("\n")[:-1 if len(head) == 4096 else None]
             if ln.strip() and not ln.lstrip().startswith(("#", "%", "//"))]
    if not lines:
        return None
    toks = lines[0].split()
    # GraspDB: most of the first lines (not necessarily the first: a damaged first line is quarantined by the reader)
    head_lines = lines[:_DETECT_LINES]
    if sum(_is_graspdb_line(ln) for ln in head_lines) * 2 > len(head_lines):
        return "graspdb"
    # interval-annotation sidecars look like "start end label"
    if all(re.match(r"^\s*\d+\s+\d+\s+\S", ln) for ln in lines) and not all(_is_number(t.encode()) for t in toks):
        return None
    # delimited glove data: a numeric row with at least 18 fields (the smallest glove) near the top
    for ln in lines[:_DETECT_LINES]:
        fields = [f for f in re.split(r"[,;\t| ]+", ln.strip()) if f]
        if len(fields) >= 18 and sum(_is_number(f.encode()) for f in fields) >= 18:
            return "csv"
    return None
