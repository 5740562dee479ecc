"""Which settings a glove recording gets, and reading it: the precedence of options, sidecars and file names.

Per recording, a setting comes from (first that gives one): the command-line option, the recording's
own sidecar ``<stem>.json``, its row in a trials CSV (``--annotations`` or ``trials.csv`` found
next to it), what the file itself says (GraspDB names ``su##``/``ex##``, .mat subjects), then the
default.  A ``calibration.json`` in the recording's folder or a parent (up to the searched root)
calibrates raw readings.  Pure functions of paths and options; nothing is written.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from handpipe.schemas.errors import InputError

from . import annotations as ann
from . import formats as fmt
from .calibration import Calibration, load_calibration
from .ingest import auto_layout
from .layouts import Layout, load_layout
from .mapping import DEFAULT_MAPPING, SensorMapping, load_mapping


def is_interval_file(p: Path) -> bool:
    """An interval sidecar ('start end label') rather than a trials CSV (header with 'trial'/'file')."""
    if not p.exists():
        return False
    first = next((ln for ln in p.read_text(errors="replace").splitlines() if ln.strip() and not ln.lstrip().startswith("#")), "")
    head = [h.strip().lower() for h in first.split(",")]
    return not ("trial" in head or "file" in head)


def sidecar_settings(path: Path, root: Path, o: dict[str, Any]) -> dict[str, Any]:
    """Per-recording settings: recording sidecar <stem>.json over the trials CSV row."""
    trials_file = o["annotations"] if o["annotations"] and not is_interval_file(Path(o["annotations"])) else None
    trials_file = Path(trials_file) if trials_file else ann.find_trials_sidecar(path, root)
    row: dict[str, Any] = {}
    if trials_file:
        t = ann.read_trials_sidecar(trials_file)
        row = dict(t.get(str(path.resolve())) or t.get(path.stem) or {})
        if not row and path.name in t and list(t).count(path.name) == 1:
            row = dict(t[path.name])
        if "rate_hz" in row:
            row["rate_hz"] = float(row["rate_hz"])
        row["_trials"] = str(trials_file)
    side = ann.read_recording_sidecar(path)
    row.update({k: v for k, v in side.items() if v is not None})
    named_by = side.get("_path") if side.get("calibration") else row.get("_trials")
    if row.get("calibration") and not o.get("allow_outside"):
        # a path written inside a data file is relative to that file and must stay in the input tree
        trees = [Path(root), path.parent] + ([Path(named_by).parent] if named_by else [])
        if not any(_inside(Path(row["calibration"]), t) for t in trees):
            raise InputError(f"{named_by or path}: expected a calibration file inside the input folder {root}, found a path "
                             f"leading outside it ({row['calibration']}); pass --allow-outside-paths if that is intended")
    if "rate_hz" in row:
        try:
            ok = not isinstance(row["rate_hz"], bool) and 0 < float(row["rate_hz"]) < float("inf")
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise InputError(f"{named_by or side.get('_path') or path}: expected rate_hz to be a positive finite number (Hz), "
                             f"found {row['rate_hz']!r}")
        row["rate_hz"] = float(row["rate_hz"])
    if "calibration" not in row:
        for d in (path.parent, *path.parent.parents):
            c = d / "calibration.json"
            if c.exists():
                row["calibration"] = str(c)
                break
            if d.resolve() == root.resolve():
                break
    return row


def _inside(p: Path, root: Path) -> bool:
    try:
        p.resolve().relative_to(root.resolve())
        return True
    except ValueError:
        return False


def sidecar_inputs(found: list[tuple[Path, str, Path]], allow_outside: bool = False) -> list[Path]:
    """Every sidecar file the recordings' settings come from (they enter the stage fingerprint)."""
    extra = set()
    for f, _, root in found:
        for c in (ann.find_interval_annotations(f), f.with_suffix(".json") if f.suffix else None, f.parent / ann.TRIALS_SIDECAR):
            if c is not None and c.exists() and c != f:
                extra.add(c)
        side = sidecar_settings(f, root, {"annotations": None, "allow_outside": allow_outside})
        for k in ("calibration", "_trials", "_path"):
            if side.get(k) and Path(side[k]).exists():
                extra.add(Path(side[k]))
    return sorted(extra)


def resolve_format(f: str, side: dict[str, Any], auto_format: bool) -> str:
    """The detected/forced format, unless the sidecar names one and the format was auto."""
    return side["format"] if auto_format and side.get("format") in fmt.FORMATS else f


def read_recordings(path: Path, f: str, o: dict[str, Any], side: dict[str, Any],
                    progress: Callable[[int], None] | None = None, **graspdb_range: Any) -> list[fmt.RawRecording]:
    """Read one file (or a chunk of it: a GraspDB ``byte_range=``, serial ``records=``) in format ``f``."""
    rate = o["rate"] or side.get("rate_hz")
    if f == "graspdb":
        recs = [fmt.read_graspdb(path, progress=progress, threads=o.get("threads"), **graspdb_range)]
    elif f == "csv":
        recs = [fmt.read_delimited(path, rate=rate, time_column=o["time_column"], units="rad")]
        if o.get("time_units") == "ms" and recs[0].t is not None:
            recs[0].t = recs[0].t / 1000.0
            if "t0" in recs[0].meta:
                recs[0].meta["t0"] /= 1000.0
    elif f == "serial":
        recs = [fmt.read_serial_capture(path, serial_sensors(o, side), rate=rate, progress=progress,
                                        records=graspdb_range.get("records"))]
    elif f == "mat":
        recs = fmt.read_mat(path, o["var"], rate=rate)
    else:
        raise InputError(f"{path}: expected --format one of auto, {', '.join(fmt.FORMATS)}, found {f!r}")
    units = o["units"] if o["units"] != "auto" else side.get("units")
    for r in recs:
        if units:
            r.units = units
        if r.n_rows == 0 and not graspdb_range:   # a chunk of a file may hold only comments
            raise InputError.at(path, None, "data rows", "none (empty recording)")
    return recs


def serial_sensors(o: dict[str, Any], side: dict[str, Any]) -> int | None:
    """Sensors per serial record from the layout option or sidecar (None: detected from the capture)."""
    lay = o["layout"] or side.get("layout")
    return load_layout(lay).n_sensors if lay and lay != "auto" else None


def interval_annotations(path: Path, o: dict[str, Any]) -> tuple[Path | None, list | None]:
    """The interval annotation file of a recording (``--annotations`` if it is one, else the sidecar) and its intervals."""
    a = Path(o["annotations"]) if o["annotations"] and is_interval_file(Path(o["annotations"])) else ann.find_interval_annotations(path)
    return a, (fmt.read_graspdb_annotations(a) if a else None)


@dataclass
class RecordingSettings:
    layout: Layout
    calibration: Calibration | None
    calibration_file: str | None
    mapping: SensorMapping
    subject: str
    session: str
    trial: str
    rate: float | None
    labels: dict[str, Any]


def recording_settings(rec: fmt.RawRecording, path: Path, f: str, side: dict[str, Any], o: dict[str, Any],
                       layout: str | None = None) -> RecordingSettings:
    """The settings of one recording (the precedence of the module docstring).  ``layout`` overrides the
    auto-detection (a chunk of a recording takes the layout of the whole)."""
    names = ann.parse_graspdb_name(path.stem) if f == "graspdb" else {}
    lay_spec = layout or o["layout"] or side.get("layout") or "auto"
    lay = auto_layout(rec) if lay_spec == "auto" else load_layout(lay_spec)
    if o["calibration"] and rec.units != "raw":
        raise InputError.at(path, None, "raw readings for --calibration", f"angles in {rec.units}",
                            "drop --calibration, or say --units raw")
    cal_path = o["calibration"] or side.get("calibration")
    cal = load_calibration(cal_path, lay) if cal_path and rec.units == "raw" else None
    sensors = cal.outputs if cal is not None else None
    mapping = load_mapping(o["mapping"] or DEFAULT_MAPPING, lay, sensors)
    trial = str(side.get("trial") or path.stem) + rec.meta.get("trial_suffix", "")
    subject = o["subject"] or side.get("subject") or rec.meta.get("subject") or names.get("subject") or "unknown"
    session = o["session"] or side.get("session") or names.get("session") or "1"
    labels = {k: side.get(k) or names.get(k) for k in ("grasp", "object")}
    if side.get("phase"):
        labels["phase"] = side["phase"]
    return RecordingSettings(lay, cal, cal_path if cal is not None else None, mapping, str(subject), str(session), trial,
                             o["rate"] or side.get("rate_hz"), labels)
