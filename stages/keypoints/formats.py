"""Readers of 3D hand keypoint files: CSV, NumPy, MediaPipe, DexYCB, InterHand2.6M, RHD / COCO-style JSON.

Each reader parses one file structure and returns ``Records``: keypoints in the format's source order,
converted here to the canonical order (``schemas/keypoints/<format>.json`` → ``order``) and to metres,
in the source frame (camera or world), plus ids and per-joint confidences.  Rows a reader cannot parse
go to the quarantine list with the file, line / record and the reason; readers never drop a row.
"""
from __future__ import annotations

import csv
import io as _io
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pandas as pd

from handpipe.schemas import KeypointFormat, KeypointLayout, load_keypoint_format
from handpipe.schemas.errors import InputError
from handpipe.schemas.keypoint_files import UNITS

ID_COLUMNS = ("subject", "session", "trial", "frame", "t", "hand", "grasp", "object", "phase")
SIDES = ("right", "left")


@dataclass
class Records:
    """Rows of keypoints from one or more files (canonical order, metres, source frame)."""
    xyz: np.ndarray                 # (N, 21, 3) m, NaN = missing joint
    conf: np.ndarray                # (N, 21) 0..1, NaN = the source gives none
    ids: dict[str, list]            # id column → values (None = unknown): subject, session, trial, frame, t, hand, …
    source: list[str]               # file of each row
    record: list[int]               # line (text) / record index (JSON, arrays) of each row in its file
    src_frame: list[str]            # camera | world per row
    absent: list[str | None]        # reason the source marks the row as "no hand" (all -1, all invalid), else None
    quarantine: list[tuple] = field(default_factory=list)  # (source, line, reason, content)

    @property
    def n(self) -> int:
        return len(self.source)


def _empty(layout: KeypointLayout) -> Records:
    return Records(np.zeros((0, layout.n, 3)), np.zeros((0, layout.n)), {c: [] for c in ID_COLUMNS}, [], [], [], [])


def concat(parts: Sequence[Records], layout: KeypointLayout) -> Records:
    if not parts:
        return _empty(layout)
    out = Records(np.concatenate([p.xyz for p in parts]), np.concatenate([p.conf for p in parts]),
                  {c: [v for p in parts for v in p.ids[c]] for c in ID_COLUMNS},
                  [s for p in parts for s in p.source], [r for p in parts for r in p.record],
                  [s for p in parts for s in p.src_frame], [a for p in parts for a in p.absent],
                  [q for p in parts for q in p.quarantine])
    return out


def _records(layout, xyz, conf, ids, source, record, frame, absent=None, quarantine=None) -> Records:
    n = len(xyz)
    full = {c: list(ids[c]) if c in ids and len(ids[c]) == n else [None] * n for c in ID_COLUMNS}
    return Records(np.asarray(xyz, float).reshape(n, layout.n, 3), np.asarray(conf, float).reshape(n, layout.n), full,
                   [str(source)] * n, list(record), [frame] * n, list(absent or [None] * n), list(quarantine or []))


def _side(v: Any, where: str) -> str | None:
    if v is None or (isinstance(v, float) and np.isnan(v)) or v == "":
        return None
    s = str(v).strip().lower()
    if s in ("right", "r"):
        return "right"
    if s in ("left", "l"):
        return "left"
    raise InputError(f"{where}: expected hand 'right' or 'left', found {v!r}")


# --------------------------------------------------------------------------- csv (csv, mediapipe CSV)
def _column_map(header: list[str], fmt: KeypointFormat, layout: KeypointLayout) -> tuple[dict, dict]:
    """(canonical joint → (col_x, col_y, col_z)), (canonical joint → conf column) from a CSV header."""
    low = {h.strip().lower(): i for i, h in enumerate(header)}
    names = {}
    for src, canon in zip(fmt.source_names, fmt.order):
        names.setdefault(src.lower(), canon)
        names.setdefault(canon.lower(), canon)
    xyz, conf = {}, {}
    for key, canon in names.items():
        cols = [low.get(f"{key}_{a}") for a in "xyz"]
        if all(c is not None for c in cols):
            xyz.setdefault(canon, cols)
        c = low.get(f"{key}_conf", low.get(f"{key}_visibility"))
        if c is not None:
            conf.setdefault(canon, c)
    if not xyz:  # numbered columns x0 y0 z0 … in the format's source order
        for k, canon in enumerate(fmt.order):
            cols = [low.get(f"{a}{k}") for a in "xyz"]
            if all(c is not None for c in cols):
                xyz[canon] = cols
                if f"c{k}" in low:
                    conf[canon] = low[f"c{k}"]
    return xyz, conf


def read_csv(path: Path, fmt: KeypointFormat, layout: KeypointLayout, frame: str) -> Records:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: expected a readable UTF-8 CSV file, found {e.__class__.__name__}") from None
    rows = list(csv.reader(_io.StringIO(text)))
    if not rows:
        raise InputError(f"{path}:1: expected a header row, found an empty file")
    header = rows[0]
    xyz_cols, conf_cols = _column_map(header, fmt, layout)
    missing = [n for n in layout.names if n not in xyz_cols]
    if missing:
        raise InputError(f"{path}:1: expected columns <joint>_x/_y/_z for the {layout.n} joints (names of format "
                         f"{fmt.name!r}: {', '.join(fmt.source_names[:3])}, …) or x0..z{layout.n - 1}; "
                         f"found none for {', '.join(missing[:4])}{'…' if len(missing) > 4 else ''}")
    low = {h.strip().lower(): i for i, h in enumerate(header)}
    id_cols = {c: low[c] for c in ID_COLUMNS if c in low}
    if "t" not in id_cols and "timestamp_ms" in low:
        id_cols["timestamp_ms"] = low["timestamp_ms"]
    if "hand" not in id_cols and "handedness" in low:
        id_cols["hand"] = low["handedness"]
    order = [c for n in layout.names for c in xyz_cols[n]]
    width = len(header)
    quarantine = []
    good, lines = [], []
    for line, r in enumerate(rows[1:], start=2):
        if not r or all(not v.strip() for v in r):
            continue  # blank line
        if len(r) != width:
            quarantine.append((str(path), line, f"expected {width} fields (as the header), found {len(r)}", ",".join(r)[:200]))
            continue
        good.append(r)
        lines.append(line)
    # numbers column by column (vectorised): an empty cell or "nan" is a missing value, anything else
    # that is not a number quarantines its line
    A = np.array(good, dtype=object).reshape(len(good), width)

    def numeric(cols: list[int]) -> tuple[np.ndarray, np.ndarray]:
        if not cols:
            return np.zeros((len(good), 0)), np.zeros(len(good), bool)
        txt = pd.DataFrame(A[:, cols]).apply(lambda c: c.str.strip())
        val = txt.apply(pd.to_numeric, errors="coerce").to_numpy(float)
        bad = np.isnan(val) & ~txt.isin(["", "nan", "NaN", "NAN"]).to_numpy()
        return val, bad.any(axis=1)
    xyz, bad_xyz = numeric(order)
    cidx = [conf_cols.get(n) for n in layout.names]
    cv, bad_c = numeric([c for c in cidx if c is not None])
    conf = np.full((len(good), layout.n), np.nan)
    conf[:, [k for k, c in enumerate(cidx) if c is not None]] = cv
    num_ids = {c: numeric([id_cols[c]]) for c in ("frame", "t", "timestamp_ms") if c in id_cols}
    bad = bad_xyz | bad_c
    for c, (v, b) in num_ids.items():
        bad |= b
        if c == "frame":
            bad |= np.isfinite(v[:, 0]) & (v[:, 0] != np.round(v[:, 0]))
    sides = [None] * len(good)
    if "hand" in id_cols:
        for k, r in enumerate(good):
            try:
                sides[k] = _side(r[id_cols["hand"]], f"{path}:{lines[k]}")
            except InputError:
                bad[k] = True
    for k in np.flatnonzero(bad):
        quarantine.append((str(path), lines[k], "expected numbers for the coordinates, confidences, frame and t (empty or "
                           "nan = missing) and right/left for the hand, found a value that is not", ",".join(good[k])[:200]))
    keep = np.flatnonzero(~bad)
    xyz, conf = xyz[keep], conf[keep]
    rec = [lines[k] for k in keep]
    ids: dict[str, list] = {c: [None] * len(keep) for c in ID_COLUMNS}
    for c in ("subject", "session", "trial", "grasp", "object", "phase"):
        if c in id_cols:
            ids[c] = [good[k][id_cols[c]].strip() or None for k in keep]
    if "frame" in id_cols:
        ids["frame"] = [None if not np.isfinite(v) else int(v) for v in num_ids["frame"][0][keep, 0]]
    if "t" in id_cols or "timestamp_ms" in id_cols:
        tv = num_ids["t"][0][keep, 0] if "t" in id_cols else num_ids["timestamp_ms"][0][keep, 0] / 1000.0
        ids["t"] = [None if np.isnan(v) else float(v) for v in tv]   # empty / nan: unknown; ±inf: quarantined later
    ids["hand"] = [sides[k] for k in keep]
    n = len(keep)
    if "trial" not in id_cols:
        ids["trial"] = [path.stem] * n
    if "frame" not in id_cols:
        ids["frame"] = list(range(n))
    else:
        # rows without a frame number take their position (never two rows guessed onto one frame)
        ids["frame"] = [f if f is not None else i for i, f in enumerate(ids["frame"])]
    return _records(layout, xyz.reshape(n, layout.n, 3), conf, ids, path, rec, frame, quarantine=quarantine)


# --------------------------------------------------------------------------- npy
def read_npy(path: Path, fmt: KeypointFormat, layout: KeypointLayout, frame: str) -> Records:
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: expected a NumPy .npy array of keypoints, found an unreadable file ({e})") from None
    if not np.issubdtype(a.dtype, np.number):
        raise InputError(f"{path}: expected a numeric array, found dtype {a.dtype}")
    J = layout.n
    if a.shape == (J, 3) or a.shape == (J, 4):
        a = a[None]
    if a.ndim == 2 and a.shape[1] == 3 * J:
        a = a.reshape(len(a), J, 3)
    if a.ndim != 3 or a.shape[1] != J or a.shape[2] not in (3, 4):
        raise InputError(f"{path}: expected an array of shape (frames, {J}, 3), (frames, {J}, 4), (frames, {3 * J}) "
                         f"or ({J}, 3), found {a.shape}")
    perm = fmt.permutation(layout)
    a = a.astype(float)[:, perm]
    conf = a[:, :, 3] if a.shape[2] == 4 else np.full(a.shape[:2], np.nan)
    n = len(a)
    return _records(layout, a[:, :, :3], conf, {"trial": [path.stem] * n, "frame": list(range(n))}, path, range(n), frame)


# --------------------------------------------------------------------------- JSON helpers
def _load_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except OSError as e:
        raise InputError(f"{path}: expected a readable JSON file, found {e.__class__.__name__}") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{path}:{e.lineno}: expected JSON, found invalid JSON ({e.msg})") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: expected a UTF-8 JSON file, found binary data") from None


def _points(v: Any, J: int) -> np.ndarray | None:
    """A list of J points (lists or {x, y, z} dicts) → (J, 3) or (J, 4) with a 4th confidence; None if malformed."""
    if not isinstance(v, list) or len(v) != J:
        return None
    out = np.full((J, 4), np.nan)
    for k, p in enumerate(v):
        if isinstance(p, dict):
            try:
                out[k, :3] = [float(p["x"]), float(p["y"]), float(p["z"])]
            except (KeyError, TypeError, ValueError):
                return None
            c = p.get("visibility", p.get("presence"))
            if isinstance(c, (int, float)) and not isinstance(c, bool):
                out[k, 3] = float(c)
        elif isinstance(p, list) and len(p) >= 3:
            try:
                out[k, :len(p[:4])] = [float(x) for x in p[:4]]
            except (TypeError, ValueError):
                return None
        else:
            return None
    return out


# --------------------------------------------------------------------------- mediapipe
def _mp_side(h: Any) -> str | None:
    """Handedness of one hand in Tasks ([{category_name, score}]) or Solutions ({classification: [{label}]}) form."""
    if isinstance(h, dict) and "classification" in h:
        h = h["classification"]
    if isinstance(h, list) and h:
        h = h[0]
    if isinstance(h, dict):
        lab = h.get("category_name", h.get("label", h.get("display_name")))
        return _side(lab, "handedness") if lab else None
    return None


def read_mediapipe(path: Path, fmt: KeypointFormat, layout: KeypointLayout, frame: str) -> Records:
    if path.suffix.lower() == ".csv":
        return read_csv(path, fmt, layout, frame)
    d = _load_json(path)
    frames = d.get("frames", d) if isinstance(d, dict) else d
    if isinstance(frames, dict):
        frames = [frames]
    if not isinstance(frames, list):
        raise InputError(f"{path}: expected a list of MediaPipe results (or {{\"frames\": [...]}}), found {type(frames).__name__}")
    J = layout.n
    perm = fmt.permutation(layout)
    xyz, conf, rec, quarantine = [], [], [], []
    ids: dict[str, list] = {c: [] for c in ID_COLUMNS}
    for i, fr in enumerate(frames):
        if not isinstance(fr, dict):
            quarantine.append((str(path), i, "expected a result object per frame", repr(fr)[:200]))
            continue
        hands = fr.get("hand_world_landmarks", fr.get("multi_hand_world_landmarks", fr.get("world_landmarks")))
        sides = fr.get("handedness", fr.get("multi_handedness", []))
        if hands is None:
            quarantine.append((str(path), i, "expected hand_world_landmarks (Tasks) or multi_hand_world_landmarks "
                               "(Solutions), found neither", ", ".join(map(str, fr))[:200]))
            continue
        fidx = fr.get("frame", fr.get("frame_index", i))
        t = fr.get("t", fr["timestamp_ms"] / 1000.0 if isinstance(fr.get("timestamp_ms"), (int, float)) else None)
        for k, hnd in enumerate(hands):
            if isinstance(hnd, dict) and "landmark" in hnd:
                hnd = hnd["landmark"]
            P = _points(hnd, J)
            if P is None:
                quarantine.append((str(path), i, f"hand {k}: expected {J} landmarks with x, y, z", repr(hnd)[:200]))
                continue
            try:
                side = _mp_side(sides[k]) if k < len(sides) else None
            except InputError:
                side = None
            xyz.append(P[perm, :3])
            conf.append(P[perm, 3])
            rec.append(i)
            for c, v in (("frame", int(fidx)), ("t", t), ("hand", side)):
                ids[c].append(v)
    n = len(xyz)
    ids["trial"] = [path.stem] * n
    return _records(layout, np.array(xyz).reshape(n, J, 3), np.array(conf).reshape(n, J), ids, path, rec, frame,
                    quarantine=quarantine)


# --------------------------------------------------------------------------- dexycb
def read_dexycb(path: Path, fmt: KeypointFormat, layout: KeypointLayout, frame: str) -> Records:
    try:
        z = np.load(path, allow_pickle=False)
        j3 = np.asarray(z["joint_3d"], float)
    except KeyError:
        raise InputError(f"{path}: expected a DexYCB labels npz with 'joint_3d', found keys {list(z.keys())}") from None
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: expected a DexYCB labels_*.npz file, found an unreadable file ({e})") from None
    J = layout.n
    if j3.shape not in ((1, J, 3), (J, 3)):
        raise InputError(f"{path}: expected joint_3d of shape (1, {J}, 3), found {j3.shape}")
    j3 = j3.reshape(1, J, 3)[:, fmt.permutation(layout)]
    absent = "no hand: every joint is -1 (DexYCB's no-hand marker)" if np.all(j3 == -1) else None
    m = re.search(r"(\d+)$", path.stem)
    fidx = int(m.group(1)) if m else 0
    return _records(layout, j3, np.full((1, J), np.nan), {"trial": [path.parent.name or path.stem], "frame": [fidx]},
                    path, [0], frame, absent=[absent])


# --------------------------------------------------------------------------- interhand
_IH_SUFFIX = ("_joint_3d.json", "_camera.json", "_data.json")


def interhand_files(path: Path) -> tuple[Path, Path, Path]:
    """The annotation triple from any one of its files (or a folder holding exactly one triple)."""
    if path.is_dir():
        js = sorted(path.glob("*_joint_3d.json"))
        if len(js) != 1:
            raise InputError(f"{path}: expected one *_joint_3d.json in the folder, found {len(js)}; pass the file")
        path = js[0]
    name = path.name
    for suf in _IH_SUFFIX:
        if name.endswith(suf):
            stem = name[: -len(suf)]
            trio = tuple(path.with_name(stem + s) for s in _IH_SUFFIX)
            for p in trio:
                if not p.exists():
                    raise InputError(f"{p}: expected the InterHand2.6M file next to {path.name}, found nothing")
            return trio  # type: ignore[return-value]
    raise InputError(f"{path}: expected an InterHand2.6M *_joint_3d.json, *_camera.json or *_data.json file")


def read_interhand(path: Path, fmt: KeypointFormat, layout: KeypointLayout, frame: str) -> Records:
    jpath, cpath, dpath = interhand_files(path)
    joints, cams, data = _load_json(jpath), _load_json(cpath), _load_json(dpath)
    J = layout.n
    perm = np.array(fmt.permutation(layout))
    blocks = fmt.hand_blocks or {"right": 0}
    images = data.get("images", []) if isinstance(data, dict) else []
    xyz, conf, rec, absent, quarantine = [], [], [], [], []
    ids: dict[str, list] = {c: [] for c in ID_COLUMNS}

    def add(P, valid, side, subj, trial, fidx, k, reason=None):
        xyz.append(P)
        conf.append(valid)
        rec.append(k)
        absent.append(reason)
        for c, v in (("subject", subj), ("trial", trial), ("frame", fidx), ("hand", side)):
            ids[c].append(v)

    def hands_of(entry, where):
        wc = np.asarray(entry.get("world_coord"), float)
        jv = np.asarray(entry.get("joint_valid"), float).reshape(-1)
        if wc.shape != (2 * J, 3) or jv.shape != (2 * J,):
            raise InputError(f"{where}: expected world_coord ({2 * J} x 3) and joint_valid ({2 * J}), "
                             f"found {wc.shape} and {jv.shape}")
        kind = str(entry.get("hand_type", "interacting"))
        sides = ("right", "left") if kind == "interacting" else (kind,)
        out = []
        for s in sides:
            if s not in blocks:
                raise InputError(f"{where}: expected hand_type right, left or interacting, found {kind!r}")
            sl = blocks[s] + perm
            P, v = wc[sl] * UNITS[fmt.units], jv[sl]
            P[v <= 0] = np.nan
            reason = "no hand: no valid joint (joint_valid all false)" if not (v > 0).any() else None
            out.append((s, P, v, reason))
        return out

    subj_of = {(str(im.get("capture")), str(im.get("frame_idx"))): im for im in images}
    if frame == "world":
        k = 0
        for cap, frames_ in joints.items():
            for fidx, entry in frames_.items():
                im = subj_of.get((str(cap), str(fidx)), {})
                for s, P, v, reason in hands_of(entry, f"{jpath}: capture {cap} frame {fidx}"):
                    add(P, v, s, f"S{im['subject']}" if "subject" in im else None,
                        im.get("seq_name", f"capture{cap}"), int(fidx), k, reason)
                k += 1
    else:  # one row per image: its camera's view, p_cam = R (p_world - campos)
        for k, im in enumerate(images):
            cap, fidx, cam = str(im.get("capture")), str(im.get("frame_idx")), str(im.get("camera"))
            entry = joints.get(cap, {}).get(fidx)
            c = cams.get(cap, {})
            if entry is None or cam not in c.get("camrot", {}):
                quarantine.append((str(dpath), k, f"expected joints for capture {cap} frame {fidx} and camera {cam} in "
                                   f"{jpath.name} / {cpath.name}, found none", str(im.get("file_name"))[:200]))
                continue
            R = np.asarray(c["camrot"][cam], float)
            T = np.asarray(c["campos"][cam], float) * UNITS[fmt.units]
            for s, P, v, reason in hands_of(entry, f"{jpath}: capture {cap} frame {fidx}"):
                add((P - T) @ R.T, v, s, f"S{im['subject']}" if "subject" in im else None,
                    f"{im.get('seq_name', 'capture' + cap)}/cam{cam}", int(fidx), k, reason)
    n = len(xyz)
    src = jpath if frame == "world" else dpath
    return _records(layout, np.array(xyz).reshape(n, J, 3), np.array(conf).reshape(n, J), ids, src, rec, frame,
                    absent=absent, quarantine=quarantine)


# --------------------------------------------------------------------------- rhd / coco
def read_coco(path: Path, fmt: KeypointFormat, layout: KeypointLayout, frame: str) -> Records:
    d = _load_json(path)
    if not isinstance(d, dict) or not isinstance(d.get("annotations"), list):
        raise InputError(f"{path}: expected a COCO-style JSON object with 'annotations', found {type(d).__name__}")
    J = layout.n
    perm = fmt.permutation(layout)
    xyz, conf, rec, quarantine = [], [], [], []
    ids: dict[str, list] = {c: [] for c in ID_COLUMNS}
    for k, an in enumerate(d["annotations"]):
        P = _points(an.get("joint_cam"), J) if isinstance(an, dict) else None
        if P is None:
            quarantine.append((str(path), k, f"annotation {k}: expected joint_cam ({J} x 3)",
                               repr(an.get("joint_cam") if isinstance(an, dict) else an)[:200]))
            continue
        kp = np.asarray(an.get("keypoints", []), float) if isinstance(an.get("keypoints"), list) else np.zeros(0)
        vis = kp.reshape(J, -1)[:, 2] if kp.size == 3 * J else np.full(J, np.nan)
        try:
            side = _side(an.get("hand_type"), f"{path}: annotation {k}")
        except InputError as e:
            quarantine.append((str(path), k, str(e), repr(an.get("hand_type"))[:200]))
            continue
        xyz.append(P[perm, :3] * UNITS[fmt.units])
        conf.append(np.clip(vis[perm], 0, 1))
        rec.append(k)
        ids["frame"].append(int(an.get("image_id", k)))
        ids["hand"].append(side)
        ids["trial"].append(path.stem)
        ids["subject"].append(None)
    n = len(xyz)
    return _records(layout, np.array(xyz).reshape(n, J, 3), np.array(conf).reshape(n, J), ids, path, rec, frame,
                    quarantine=quarantine)


READERS = {"csv": read_csv, "npy": read_npy, "mediapipe": read_mediapipe, "dexycb": read_dexycb,
           "interhand": read_interhand, "coco": read_coco}
# readers that convert units themselves (InterHand / COCO files say mm; their converter scales before any transform)
_SELF_SCALED = ("interhand", "coco")


def detect_format(path: Path) -> str:
    """--format auto: from the file name and a peek at the content."""
    name = path.name.lower()
    if path.is_dir():
        if any(path.glob("*_joint_3d.json")):
            return "interhand"
        if any(path.glob("labels_*.npz")):
            return "dexycb"
        raise InputError(f"{path}: expected keypoint files in the folder (labels_*.npz, *_joint_3d.json), found none; pass the files")
    if any(name.endswith(s) for s in _IH_SUFFIX):
        return "interhand"
    if name.endswith(".npz"):
        return "dexycb"
    if name.endswith(".npy"):
        return "npy"
    if name.endswith(".csv"):
        head = path.read_text(errors="replace").split("\n", 1)[0].lower()
        return "mediapipe" if ("index_finger_mcp_x" in head or "pinky_tip_x" in head) else "csv"
    if name.endswith(".json"):
        text = path.read_text(errors="replace")[:200000]
        if "world_landmarks" in text:
            return "mediapipe"
        if "joint_cam" in text:
            return "rhd" if "forefinger" in text or "rhd" in name else "coco"
    raise InputError(f"{path}: cannot tell the keypoint format from the file; pass `format` "
                     f"(csv, npy, mediapipe, dexycb, interhand, rhd, coco or a format .json)", param="format")


def expand_paths(paths: Sequence[Path], fmt_name: str) -> list[Path]:
    """Folders → their keypoint files (DexYCB labels_*.npz; one InterHand triple); files as given."""
    out = []
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise InputError(f"{p}: expected a keypoint file or folder, found nothing there")
        if p.is_dir():
            if fmt_name == "interhand" or (fmt_name == "auto" and any(p.glob("*_joint_3d.json"))):
                out.append(interhand_files(p)[0])
            else:
                files = sorted(p.rglob("labels_*.npz")) or sorted(q for q in p.iterdir() if q.suffix.lower() in (".csv", ".npy", ".json"))
                if not files:
                    raise InputError(f"{p}: expected keypoint files in the folder, found none")
                out += files
        else:
            out.append(interhand_files(p)[0] if any(p.name.endswith(s) for s in _IH_SUFFIX) else p)
    return list(dict.fromkeys(out))


def read_keypoints(paths: Sequence[Path], fmt_name: str, layout: KeypointLayout, units: str | None = None,
                   frame: str | None = None, camera: "Camera | None" = None) -> tuple[Records, dict[str, str]]:
    """Read every file; returns the records and the format used per file.  ``frame``: the frame of CSV/npy
    coordinates, or the frame to express InterHand2.6M joints in (its own cameras); a ``camera`` with
    extrinsics moves every world-frame row into that camera."""
    parts, used = [], {}
    for p in expand_paths(paths, fmt_name):
        name = detect_format(p) if fmt_name == "auto" else fmt_name
        fmt = load_keypoint_format(name)
        declared = fmt.reader in ("csv", "npy")  # files that do not say their frame: --frame declares it
        fr = (frame or fmt.frame) if declared or fmt.reader == "interhand" else fmt.frame
        extr = camera is not None and camera.R is not None
        if frame == "camera" and fr == "world" and not extr:
            raise InputError(f"frame=camera: format {fmt.name!r} gives world-frame keypoints; pass a `camera` file with "
                             f"extrinsics R, t (world -> camera) to move them into the camera frame", param=("frame", "camera"))
        r = READERS[fmt.reader](p, fmt, layout, fr)
        scale = UNITS[units or fmt.units]
        if fmt.reader in _SELF_SCALED:
            if units and units != fmt.units:
                r.xyz *= UNITS[units] / UNITS[fmt.units]
        else:
            r.xyz *= scale
        if extr:  # a camera with extrinsics: every world-frame row into that camera
            r = to_camera(r, camera)
        parts.append(r)
        used[str(p)] = fmt.name
    return concat(parts, layout), used


@dataclass
class Camera:
    """A --camera file: intrinsics (for reprojection; kept in the keypoints table's metadata) and/or a
    world → camera transform ``p_cam = R·p_world + t`` (m) that moves world-frame keypoints into the camera."""
    intrinsics: dict[str, float] | None
    R: np.ndarray | None
    t: np.ndarray | None
    source: str


def load_camera(path: Path) -> Camera:
    """JSON/YAML with intrinsics (fx, fy, cx/ppx, cy/ppy — also under ``color``, as DexYCB's ``<serial>_640x480.yml``)
    and/or extrinsics ``R`` (3 × 3) + ``t`` (3, m) world → camera."""
    from ..rgbd.intrinsics import _yaml_load, intrinsics_from_dict

    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: expected a camera JSON/YAML file, found {e.__class__.__name__}") from None
    d = json.loads(text) if str(path).lower().endswith(".json") else _yaml_load(text, str(path))
    if not isinstance(d, dict):
        raise InputError(f"{path}: expected a camera file with intrinsics and/or R, t, found {type(d).__name__}")
    intr = None
    try:
        i = intrinsics_from_dict(d, str(path))
        intr = {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy}
    except InputError:
        pass
    R = t = None
    if "R" in d or "t" in d:
        try:
            R = np.asarray(d["R"], float).reshape(3, 3)
            t = np.asarray(d["t"], float).reshape(3)
        except (KeyError, ValueError, TypeError):
            raise InputError(f"{path}: expected extrinsics R (3 x 3) and t (3 numbers, m) world -> camera, found "
                             f"R={d.get('R')!r:.60}, t={d.get('t')!r:.60}") from None
        if np.max(np.abs(R @ R.T - np.eye(3))) > 1e-4 or np.linalg.det(R) < 0:
            raise InputError(f"{path}: expected R to be a rotation (orthonormal, det +1), found {R.tolist()}")
    if intr is None and R is None:
        raise InputError(f"{path}: expected camera intrinsics (fx, fy, cx, cy) and/or extrinsics (R, t), found neither "
                         f"(keys: {', '.join(map(str, d))})")
    return Camera(intr, R, t, str(path))


def to_camera(rec: Records, cam: Camera) -> Records:
    """World-frame rows into the camera frame of ``cam`` (needs its extrinsics)."""
    world = np.array([f == "world" for f in rec.src_frame])
    if not world.any():
        return rec
    if cam.R is None:
        raise InputError(f"{cam.source}: expected extrinsics R, t to express world-frame keypoints in the camera frame "
                         f"(frame=camera), found intrinsics only", param="frame")
    rec.xyz[world] = rec.xyz[world] @ cam.R.T + cam.t
    rec.src_frame = ["camera" if w else f for w, f in zip(world, rec.src_frame)]
    return rec
