"""RGB-D recordings on disk: discovery of the three folder layouts and image reading.

handpipe recording layout (what ``handpipe.pipeline.recordings.RecordingWriter`` writes and the simulator uses)::

    REC/
      intrinsics.json     {"format": "handpipe-rgbd", "version": 1, "fx", "fy", "cx", "cy",
                           "width", "height", "depth_scale"}   (depth_scale: PNG units per metre)
      frames.csv          frame,t,color,depth[,subject,session,trial,grasp,object,open_hand]
                          one row per frame; t in seconds; color/depth relative to REC;
                          open_hand = 1 marks the subject's open-hand calibration frame
      color/000000.png    8-bit colour (RGB content, written with OpenCV so BGR byte order on disk as usual)
      depth/000000.png    16-bit depth registered to colour: z = value / depth_scale (m); 0 = no reading

Also read:
- Open3D's RGBD folder convention: ``color/`` and ``depth/`` image folders paired by file stem (or by
  sorted order when the counts agree), ``intrinsic.json`` / ``camera_intrinsic.json`` (Open3D JSON);
- TUM RGB-D: ``rgb.txt`` and ``depth.txt`` (``timestamp path`` lines, ``#`` comments), associated by
  nearest timestamp within ``max_dt`` (or ``associations.txt``: ``t_rgb rgb t_depth depth``); depth
  scale 5000 per metre unless told otherwise; intrinsics must come from ``--intrinsics``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
import pandas as pd

from handpipe.schemas.errors import InputError

from . import png
from .intrinsics import Intrinsics, load_intrinsics

LAYOUT_FORMAT = "handpipe-rgbd"
IMAGE_EXT = (".png", ".jpg", ".jpeg")
META_COLUMNS = ("subject", "session", "trial", "grasp", "object")
DEFAULT_DEPTH_SCALE = {"handpipe": 1000.0, "open3d": 1000.0, "tum": 5000.0}


@dataclass
class Recording:
    """One folder of colour/depth pairs."""

    root: Path
    kind: str                      # "handpipe", "open3d" or "tum"
    frames: pd.DataFrame           # frame, t, color, depth (absolute paths) + known meta columns
    intrinsics: Intrinsics | None  # from the folder itself, if it has a file
    index_files: list[Path] = field(default_factory=list)  # the listing files read (hashed as inputs)

    @property
    def name(self) -> str:
        return self.root.name


# --------------------------------------------------------------------------- readers
def inside(path: Path, root: Path) -> bool:
    """Whether ``path`` (symlinks resolved) lies in the directory ``root``."""
    try:
        Path(path).resolve().relative_to(Path(root).resolve())
        return True
    except ValueError:
        return False


def _read_handpipe(root: Path, allow_outside: bool = False) -> Recording:
    src = root / "frames.csv"
    try:
        df = pd.read_csv(src, dtype={c: "string" for c in (*META_COLUMNS, "frame", "color", "depth")}, keep_default_na=True)
    except (pd.errors.ParserError, UnicodeDecodeError, ValueError) as e:
        raise InputError(f"{src}: expected a CSV with columns frame,t,color,depth, found unreadable content ({type(e).__name__})") from None
    missing = [c for c in ("frame", "t", "color", "depth") if c not in df.columns]
    if missing:
        raise InputError(f"{src}:1: expected columns frame,t,color,depth, found {list(df.columns)} (missing {missing})")
    # frame ids: non-negative integers that fit int64, unique in the recording; t finite seconds
    fr = df["frame"].astype("string").str.strip()
    bad = ~fr.fillna("").str.fullmatch(r"\d{1,18}")
    if bad.any():
        i = int(np.argmax(bad.to_numpy()))
        raise InputError.at(src, i + 2, "a non-negative integer frame id (at most 18 digits)", repr(str(df["frame"].iloc[i])))
    frame = fr.astype(np.int64)
    dup = frame.duplicated()
    if dup.any():
        i = int(np.argmax(dup.to_numpy()))
        raise InputError.at(src, i + 2, "unique frame ids", f"frame {int(frame.iloc[i])} a second time")
    t = pd.to_numeric(df["t"], errors="coerce")
    bad = ~np.isfinite(t.to_numpy(dtype=float))
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError.at(src, i + 2, "a finite time t in seconds", repr(str(df["t"].iloc[i])))
    for c in ("color", "depth"):
        for i, v in enumerate(df[c]):
            if pd.isna(v) or not str(v).strip():
                raise InputError.at(src, i + 2, f"an image path in column {c}", "an empty cell")
            if not allow_outside and not inside(root / str(v), root):
                raise InputError.at(src, i + 2, f"a {c} image inside the recording folder {root}",
                                    f"a path leading outside it ({v})", "pass --allow-outside-paths if that is intended")
    out = pd.DataFrame({"frame": frame.to_numpy(), "t": t.to_numpy(dtype=float),
                        "color": [str(root / p) for p in df["color"]], "depth": [str(root / p) for p in df["depth"]]})
    for c in META_COLUMNS:
        if c in df.columns:
            out[c] = df[c]
    if "open_hand" in df.columns:
        out["open_hand"] = pd.to_numeric(df["open_hand"], errors="coerce").fillna(0).astype(int).astype(bool)
    intr_path = root / "intrinsics.json"
    intr = load_intrinsics(intr_path) if intr_path.exists() else None
    return Recording(root, "handpipe", out, intr, [src] + ([intr_path] if intr else []))


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXT and not p.name.startswith("."))


def _read_open3d(root: Path) -> Recording:
    col, dep = _images(root / "color"), _images(root / "depth")
    if not col or not dep:
        raise InputError(f"{root}: expected images in color/ and depth/, found {len(col)} colour and {len(dep)} depth files")
    ds = {p.stem: p for p in dep}
    if all(p.stem in ds for p in col) and len(col) == len(dep):
        pairs = [(c, ds[c.stem]) for c in col]
    elif len(col) == len(dep):
        pairs = list(zip(col, dep))
    else:
        extra = sorted(set(p.stem for p in col) ^ set(ds))[:3]
        raise InputError(f"{root}: expected one depth image per colour image, found {len(col)} colour and {len(dep)} depth "
                         f"(unpaired: {', '.join(extra)}); remove the extra files")
    intr = None
    files = []
    for name in ("intrinsic.json", "camera_intrinsic.json", "intrinsics.json"):
        if (root / name).exists():
            intr = load_intrinsics(root / name)
            files.append(root / name)
            break
    df = pd.DataFrame({"frame": np.arange(len(pairs), dtype=np.int64), "t": np.nan,
                       "color": [str(c) for c, _ in pairs], "depth": [str(d) for _, d in pairs]})
    return Recording(root, "open3d", df, intr, files)


def _tum_list(path: Path) -> tuple[np.ndarray, list[str]]:
    ts, files = [], []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        try:
            ts.append(float(parts[0]))
            files.append(parts[1])
        except (ValueError, IndexError):
            raise InputError.at(path, i, "'timestamp path'", repr(line[:80])) from None
    return np.asarray(ts), files


def _read_tum(root: Path, max_dt: float = 0.02, allow_outside: bool = False) -> Recording:
    assoc = root / "associations.txt"
    if assoc.exists():
        rows = []
        for i, line in enumerate(assoc.read_text().splitlines(), 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            p = s.split()
            try:
                rows.append((float(p[0]), p[1], float(p[2]), p[3]))
            except (ValueError, IndexError):
                raise InputError.at(assoc, i, "'t_rgb rgb t_depth depth'", repr(line[:80])) from None
        t = np.array([r[0] for r in rows])
        cf, dfl = [r[1] for r in rows], [r[3] for r in rows]
        files = [assoc]
    else:
        tr, fr = _tum_list(root / "rgb.txt")
        td, fd = _tum_list(root / "depth.txt")
        if len(tr) == 0 or len(td) == 0:
            raise InputError(f"{root}: expected entries in rgb.txt and depth.txt, found {len(tr)} and {len(td)}")
        order = np.argsort(td)
        tds = td[order]
        j = np.clip(np.searchsorted(tds, tr), 1, len(tds) - 1) if len(tds) > 1 else np.zeros(len(tr), int)
        if len(tds) > 1:
            j = np.where(np.abs(tds[j - 1] - tr) <= np.abs(tds[j] - tr), j - 1, j)
        dt = np.abs(tds[j] - tr)
        ok = dt <= max_dt
        # each depth image is used once: keep the colour frame closest to it
        best: dict[int, int] = {}
        for i in np.flatnonzero(ok):
            k = int(j[i])
            if k not in best or dt[i] < dt[best[k]]:
                best[k] = int(i)
        keep = sorted(best.values())
        if not keep:
            raise InputError(f"{root}: expected rgb.txt and depth.txt timestamps within {max_dt} s of each other, found no pairs")
        t = tr[keep]
        cf = [fr[i] for i in keep]
        dfl = [fd[order[j[i]]] for i in keep]
        files = [root / "rgb.txt", root / "depth.txt"]
    if len(t) and not np.isfinite(t).all():
        raise InputError(f"{files[0]}: expected finite timestamps, found {t[~np.isfinite(t)][0]}")
    if not allow_outside:
        for f in (*cf, *dfl):
            if not inside(root / f, root):
                raise InputError(f"{files[0]}: expected images inside the recording folder {root}, found a path leading "
                                 f"outside it ({f}); pass --allow-outside-paths if that is intended")
    df = pd.DataFrame({"frame": np.arange(len(t), dtype=np.int64), "t": t - t[0] if len(t) else t,
                       "color": [str(root / c) for c in cf], "depth": [str(root / d) for d in dfl]})
    df.attrs["t0"] = float(t[0]) if len(t) else 0.0
    return Recording(root, "tum", df, None, files)


def recording_kind(root: Path) -> str | None:
    if (root / "frames.csv").is_file():
        return "handpipe"
    if (root / "associations.txt").is_file() or ((root / "rgb.txt").is_file() and (root / "depth.txt").is_file()):
        return "tum"
    if (root / "color").is_dir() and (root / "depth").is_dir():
        return "open3d"
    return None


def read_recording(root: str | Path, allow_outside: bool = False) -> Recording:
    root = Path(root)
    kind = recording_kind(root)
    if kind == "handpipe":
        return _read_handpipe(root, allow_outside)
    if kind == "tum":
        return _read_tum(root, allow_outside=allow_outside)
    if kind == "open3d":
        return _read_open3d(root)
    raise InputError(f"{root}: expected an RGB-D recording (frames.csv, color/ + depth/, or rgb.txt + depth.txt), found none")


def discover(paths: Iterable[str | Path], allow_outside: bool = False) -> list[Recording]:
    """Recordings at or below each path (a path that is itself a recording is not searched further).

    Image paths named in a recording's index files are relative to that folder and must stay inside it
    unless ``allow_outside``."""
    out: list[Recording] = []
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise InputError(f"{p}: expected a folder of RGB-D frames, found nothing there")
        if not p.is_dir():
            raise InputError(f"{p}: expected a folder of RGB-D frames, found a file")
        if recording_kind(p):
            out.append(read_recording(p, allow_outside))
            continue
        found = []
        for dirpath, dirnames, _ in os.walk(p):
            dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
            d = Path(dirpath)
            if d != p and recording_kind(d):
                found.append(d)
                dirnames[:] = []
        if not found:
            raise InputError(f"{p}: expected an RGB-D recording (frames.csv, color/ + depth/, or rgb.txt + depth.txt) in it or below, found none")
        out.extend(read_recording(d, allow_outside) for d in found)
    return out


# --------------------------------------------------------------------------- images
try:  # libspng decodes 8-bit colour PNGs ~20 % faster than OpenCV's libpng; optional
    import pyspng as _spng
except ImportError:  # pragma: no cover - depends on the environment
    _spng = None


def _read_png_bytes(path: str | Path) -> bytes | None:
    if not str(path).lower().endswith(".png"):
        return None
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError:  # missing / unreadable: OpenCV's path words the error
        return None


def _damaged(path: str | Path, what: str, e: png.PNGError) -> InputError:
    if "declares" in str(e):   # a size refused from the header, not damage
        return InputError(f"{path}: expected {what}, found a PNG that {e}")
    return InputError(f"{path}: expected {what}, found an unreadable image (damaged PNG: {e})")


def _read_color_rgb(path: str | Path, max_pixels: int | None = None, expect: tuple[int, int] | None = None) -> np.ndarray | None:
    """(h, w, 3|4) uint8 RGB(A) from a PNG via handpipe's decoder (``png.decode``) or libspng, or
    None when neither can (then OpenCV decides); InputError for a damaged PNG, or one whose header
    declares more than ``max_pixels`` or not the ``expect``-ed (width, height) (checked before inflating)."""
    data = _read_png_bytes(path)
    if data is None:
        return None
    try:
        if data[:8] == png.SIGNATURE:
            png.check_size(data, max_pixels, expect)
        im = png.decode(data, max_pixels, expect)
        if im is None and _spng is not None and data[:8] == png.SIGNATURE:
            png.verify(data)  # libspng would decode a corrupt file silently
            im = _spng.load(data)
    except png.PNGError as e:
        raise _damaged(path, "a colour image", e) from None
    except Exception:  # unusual files libspng refuses: OpenCV's decoder decides
        return None
    if im is None or im.dtype != np.uint8 or im.ndim != 3 or im.shape[2] not in (3, 4):
        return None
    return im


def read_pair(color_path: str | Path, depth_path: str | Path, channel_order: str = "bgr", max_pixels: int | None = None,
              expect: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Decode one pair: (h, w, 3) uint8 colour (``channel_order`` "bgr" as OpenCV gives, or "rgb") and
    (h, w) uint16 depth; InputError on anything else.  PNG headers are checked against ``max_pixels``
    (default ``png.MAX_PIXELS``) and ``expect`` = (width, height) before any pixel is inflated."""
    c = _read_color_rgb(color_path, max_pixels, expect)
    if c is not None:
        c = np.ascontiguousarray(c[:, :, :3]) if c.shape[2] == 4 else c  # OpenCV wants contiguous pixels
        if channel_order != "rgb":
            c = cv2.cvtColor(c, cv2.COLOR_RGB2BGR)
        return c, _read_depth(depth_path, c.shape, max_pixels)
    c = cv2.imread(str(color_path), cv2.IMREAD_UNCHANGED)
    if c is not None and channel_order == "rgb" and c.ndim == 3 and c.shape[2] >= 3:
        c = cv2.cvtColor(c[:, :, :3], cv2.COLOR_BGR2RGB)
    if c is None:
        what = "nothing there" if not Path(color_path).exists() else "an unreadable image"
        raise InputError(f"{color_path}: expected a colour image, found {what}")
    if c.ndim == 2:
        raise InputError(f"{color_path}: expected a 3-channel colour image, found a single-channel image")
    if c.shape[2] == 4:
        c = c[:, :, :3]
    if c.dtype != np.uint8:
        raise InputError(f"{color_path}: expected 8-bit colour, found {c.dtype}")
    if expect is not None and (c.shape[1], c.shape[0]) != tuple(expect):
        raise InputError(f"{color_path}: expected a {expect[0]}x{expect[1]} image as the camera intrinsics say, found {c.shape[1]}x{c.shape[0]}")
    return c, _read_depth(depth_path, c.shape, max_pixels)


def _read_depth(depth_path: str | Path, color_shape: tuple[int, ...], max_pixels: int | None = None) -> np.ndarray:
    data = _read_png_bytes(depth_path)
    try:
        expect = (color_shape[1], color_shape[0])
        if data is not None and data[:8] == png.SIGNATURE:
            png.check_size(data, max_pixels, None)
            if png.header(data)[:2] != expect:
                raise InputError(f"{depth_path}: expected depth of the colour image's size {expect[0]}x{expect[1]}, found "
                                 f"{png.header(data)[0]}x{png.header(data)[1]} (register depth to colour first)")
        d = png.decode(data, max_pixels) if data is not None else None
    except png.PNGError as e:
        raise _damaged(depth_path, "a 16-bit depth PNG", e) from None
    if d is None:
        d = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
    if d is None:
        what = "nothing there" if not Path(depth_path).exists() else "an unreadable image"
        raise InputError(f"{depth_path}: expected a 16-bit depth PNG, found {what}")
    if d.dtype != np.uint16:
        raise InputError(f"{depth_path}: expected a 16-bit depth image, found {d.dtype} "
                         f"({'8-bit depth loses the range: export 16-bit PNGs' if d.dtype == np.uint8 else 'convert to 16-bit PNG'})")
    if d.ndim != 2:
        raise InputError(f"{depth_path}: expected a single-channel depth image, found {d.shape[2]} channels")
    if d.shape != tuple(color_shape[:2]):
        raise InputError(f"{depth_path}: expected depth of the colour image's size {color_shape[1]}x{color_shape[0]}, "
                         f"found {d.shape[1]}x{d.shape[0]} (register depth to colour first)")
    return d


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image without keeping it (a PNG's from its header, nothing inflated)."""
    if str(path).lower().endswith(".png"):
        try:
            with open(path, "rb") as f:
                head = f.read(33)
            return png.header(head)[:2]
        except png.PNGError as e:
            raise _damaged(path, "an image", e) from None
        except OSError:
            pass
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise InputError(f"{path}: expected an image, found an unreadable file")
    return im.shape[1], im.shape[0]


def point_cloud(color_bgr: np.ndarray, depth_raw: np.ndarray, intr: Intrinsics, depth_scale: float,
                depth_trunc: float = 3.0):
    """An Open3D coloured point cloud of one frame (camera frame, m) — for inspecting a frame."""
    import open3d as o3d
    h, w = depth_raw.shape
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(color_bgr[:, :, ::-1])), o3d.geometry.Image(depth_raw),
        depth_scale=depth_scale, depth_trunc=depth_trunc, convert_rgb_to_intensity=False)
    return o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intr.with_size(w, h).to_open3d())

