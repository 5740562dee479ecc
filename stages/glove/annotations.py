"""Labels for glove frames: interval annotations, trials sidecars, recording sidecars, GraspDB14 names.

* Interval annotations (GraspDB14 ``<stem>_annot-.txt``): ``start end label``
  per line, 1-based inclusive frame indices -> the ``phase`` of those frames.
* Trials sidecar (``trials.csv`` next to the recordings, or ``--annotations``
  FILE.csv): a header with ``trial`` (file stem) and any of ``subject``,
  ``session``, ``grasp``, ``object`` -> per-trial labels.
* Recording sidecar ``<stem>.json``: ``rate_hz``, ``layout``, ``calibration``
  (path relative to the sidecar), ``units``, ``subject``, ``session``,
  ``trial``, ``grasp``, ``object``.
* GraspDB14 file names (``01_ex01-rad-002-grasp-su01``): object id, experiment
  (-> session ``ex01``) and subject (``su01``), after the H-BRS parsing tool.
"""
from __future__ import annotations

import csv
import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from handpipe.schemas import read_data_file
from handpipe.schemas.errors import InputError

ANNOTATION_SUFFIXES = ("_annot-.txt", "_annot.txt", ".annot.txt", "_annot-.csv")
TRIALS_SIDECAR = "trials.csv"
TRIAL_FIELDS = ("subject", "session", "grasp", "object")

# GraspDB14 object ids (H-BRS parsing tool, filename2description.m, English list)
GRASPDB_OBJECTS = (
    "ball", "pen", "bottle", "mug", "glass", "bowl", "cube", "business card", "oval jar", "bottle crate",
    "classic notebook", "cylinder small dia.", "cylinder larger dia.", "carton lying flat", "carton standing", "bottle-cap",
)


def is_annotation_file(path: Path) -> bool:
    n = path.name.lower()
    return any(n.endswith(s) for s in ANNOTATION_SUFFIXES) or "_annot" in n


def find_interval_annotations(recording: Path) -> Path | None:
    stem = recording.name[: -len(recording.suffix)] if recording.suffix else recording.name
    for suf in ANNOTATION_SUFFIXES:
        p = recording.with_name(stem + suf)
        if p.exists():
            return p
    return None


def interval_overlaps(intervals: Sequence[tuple[int, int, str]], limit: int = 3) -> list[tuple[int, int, int, int]]:
    """Up to ``limit`` pairs of intervals (start, end, start, end; 1-based frames) that share frames, in order of
    their starts (``phase_from_intervals`` gives the shared frames the later interval's label)."""
    iv = sorted((int(a), int(b)) for a, b, _ in intervals)
    out = []
    for (a1, b1), (a2, b2) in zip(iv, iv[1:]):
        if a2 <= b1:
            out.append((a1, b1, a2, b2))
            if len(out) >= limit:
                break
    return out


def phase_from_intervals(frame: np.ndarray, intervals: Sequence[tuple[int, int, str]]) -> np.ndarray:
    """Label of each 0-based frame (``None`` outside every interval); later intervals win."""
    out = np.full(len(frame), None, dtype=object)
    f1 = np.asarray(frame) + 1
    for a, b, lab in intervals:  # few intervals: vectorised over frames
        out[(f1 >= a) & (f1 <= b)] = lab
    return out


TRIALS_COLUMNS = ("trial", "file", "subject", "session", "grasp", "object", "phase", "rate_hz", "calibration", "layout", "units", "format")


def read_trials_sidecar(path: Path) -> dict[str, dict[str, str]]:
    """Per-trial labels and settings from a CSV with a header.

    Key columns: ``trial`` (file stem) and/or ``file`` (path relative to the
    CSV); value columns: subject, session, grasp, object, phase, rate_hz,
    calibration (path relative to the CSV), layout, units, format.  Other
    columns (e.g. ``task``) are ignored.  Returned keys: trial ids, file paths
    (resolved) and file names."""
    try:
        text = path.read_text(errors="replace")
    except OSError as e:
        raise InputError.at(path, None, "a readable trials CSV", str(e)) from e
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InputError.at(path, None, "a trials CSV with a header", "an empty file")
    rows = list(csv.reader(ln for _, ln in lines))
    header = [h.strip().lower() for h in rows[0]]
    if "trial" not in header and "file" not in header:
        raise InputError.at(path, lines[0][0], "a header with a 'trial' or 'file' column (and any of subject, session, grasp, object, rate_hz, calibration, layout)",
                            f"{rows[0]}")
    out: dict[str, dict[str, str]] = {}
    for (no, _), r in zip(lines[1:], rows[1:]):
        if len(r) != len(header):
            raise InputError.at(path, no, f"{len(header)} comma-separated fields", f"{len(r)}")
        d = {h: v.strip() for h, v in zip(header, r) if h in TRIALS_COLUMNS and v.strip()}
        if "rate_hz" in d:
            try:
                if not 0 < float(d["rate_hz"]) < float("inf"):
                    raise ValueError
            except ValueError as e:
                raise InputError.at(path, no, "a positive rate_hz", repr(d["rate_hz"])) from e
        for c in ("calibration", "file"):
            if "\0" in d.get(c, ""):
                raise InputError.at(path, no, f"a file path in column {c!r}", "a value with a NUL byte")
        if "calibration" in d:
            d["calibration"] = str((path.parent / d["calibration"]).resolve())
        keys = []
        if "trial" in d:
            keys.append(d["trial"])
        if "file" in d:
            fp = (path.parent / d["file"]).resolve()
            keys += [str(fp), fp.name]
        for k in keys:
            out[k] = d
    return out


def find_trials_sidecar(recording: Path, root: Path | None) -> Path | None:
    """``trials.csv`` in the recording's folder or a parent, up to ``root``."""
    d = recording.parent
    stop = root.resolve() if root is not None else d.resolve()
    while True:
        p = d / TRIALS_SIDECAR
        if p.exists():
            return p
        if d.resolve() == stop or d.parent == d:
            return None
        d = d.parent


def read_recording_sidecar(recording: Path) -> dict[str, Any]:
    p = recording.with_suffix(".json") if recording.suffix else recording.with_name(recording.name + ".json")
    if p == recording or not p.exists():
        return {}
    d = read_data_file(p, "recording sidecar")
    if not isinstance(d, dict) or d.get("kind") == "glove_calibration":
        return {}
    allowed = {"kind", "rate_hz", "layout", "calibration", "units", "subject", "session", "trial", "grasp", "object", "format", "description"}
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise InputError.at(p, None, f"recording sidecar keys {sorted(allowed)}", f"unknown key(s) {unknown}")
    if "calibration" in d:
        if not isinstance(d["calibration"], str) or "\0" in d["calibration"]:
            raise InputError.at(p, None, "'calibration' to be a file path", repr(d["calibration"])[:60])
        d["calibration"] = str((p.parent / d["calibration"]).resolve())
    d["_path"] = str(p)
    return d


def parse_graspdb_name(stem: str) -> dict[str, str]:
    """Subject, session (experiment), object from a GraspDB14 file name; {} if it is not one."""
    s = stem.lower()
    out: dict[str, str] = {}
    m = re.search(r"su(\d+)", s)
    if m and re.search(r"ra[dw]", s):
        out["subject"] = f"su{m.group(1)}"
    m = re.search(r"ex(\d\d)", s)
    if m:
        out["session"] = f"ex{m.group(1)}"
    elif "calib" in s:
        out["session"] = "calib"
    m = re.match(r"^(\d\d)_", s)
    if m and "ex" in s and "calib" not in s:
        k = int(m.group(1))
        if 1 <= k <= len(GRASPDB_OBJECTS):
            out["object"] = GRASPDB_OBJECTS[k - 1]
        m3 = re.match(r"^\d\d_(\d\d)_ex03", s)
        if m3:
            out["grasp"] = f"feix_{int(m3.group(1))}"   # experiment 3: Feix taxonomy grasp id
    return out
