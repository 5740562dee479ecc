"""Pinhole intrinsics from the files RGB-D recordings come with.

Accepted (``load_intrinsics(path)``):
- Open3D ``PinholeCameraIntrinsic`` JSON: ``width``, ``height``, ``intrinsic_matrix`` (9 numbers, column-major);
- JSON or YAML with ``fx``, ``fy``, ``cx``/``ppx``, ``cy``/``ppy`` (optional ``width``, ``height``,
  ``depth_scale``), at the top level or under ``color`` (DexYCB / RealSense files, whose depth is
  aligned to colour) or ``intrinsics``;
- ROS ``camera_info`` YAML: ``camera_matrix.data`` (row-major 3 × 3), ``image_width``, ``image_height``;
- handpipe's own recording layout (``intrinsics.json`` with ``depth_scale``), a superset of the above.

Depth is assumed registered to the colour image (one camera model for both).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from handpipe.schemas.errors import InputError


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int | None = None
    height: int | None = None
    depth_scale: float | None = None  # depth PNG units per metre, when the file says
    source: str = ""

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def with_size(self, width: int, height: int) -> "Intrinsics":
        return replace(self, width=int(width), height=int(height))

    def deproject(self, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Pixels (u right, v down) with depth z (m) → (…, 3) camera coordinates (m); NaN where z is NaN."""
        u, v, z = (np.asarray(a, dtype=float) for a in (u, v, z))
        return np.stack([(u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy, z], axis=-1)

    def to_open3d(self):
        import open3d as o3d
        if self.width is None or self.height is None:
            raise InputError(f"{self.source}: expected intrinsics with width and height, found none (give an image size)")
        return o3d.camera.PinholeCameraIntrinsic(int(self.width), int(self.height), self.fx, self.fy, self.cx, self.cy)

    def to_dict(self) -> dict[str, Any]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width,
                "height": self.height, "depth_scale": self.depth_scale}


def _yaml_load(text: str, src: str) -> Any:
    import yaml

    class _Loader(yaml.SafeLoader):
        pass

    # DexYCB's calibration files carry Python tuples (``!!python/tuple``): read them as lists, nothing else
    _Loader.add_constructor("tag:yaml.org,2002:python/tuple", lambda ld, node: ld.construct_sequence(node))
    try:
        return yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        raise InputError.at(src, line, "YAML intrinsics", f"a syntax error ({getattr(e, 'problem', e)})") from None


def _num(d: dict, keys: tuple[str, ...], src: str, where: str) -> float | None:
    for k in keys:
        if k in d and d[k] is not None:
            if isinstance(d[k], bool):
                raise InputError(f"{src}: expected {where}{k} to be a number, found {d[k]!r}")
            try:
                v = float(d[k])
            except (TypeError, ValueError):
                raise InputError(f"{src}: expected {where}{k} to be a number, found {d[k]!r}") from None
            if not np.isfinite(v):
                raise InputError(f"{src}: expected {where}{k} to be finite, found {d[k]!r}")
            return v
    return None


F_RANGE = (1.0, 1e6)   # focal length, px
SIZE_MAX = 100_000     # image side, px


def _matrix(v: Any, src: str, what: str) -> np.ndarray:
    """A 3 x 3 matrix of finite numbers from a list of 9 (or 3 rows of 3)."""
    try:
        if isinstance(v, bool) or (isinstance(v, (list, tuple)) and any(isinstance(x, bool) for x in np.ravel(np.asarray(v, dtype=object)))):
            raise ValueError("booleans")
        m = np.asarray(v, dtype=float).ravel()
    except (TypeError, ValueError):
        raise InputError(f"{src}: expected {what} to be 9 numbers, found {str(v)[:60]!r}") from None
    if m.size != 9:
        raise InputError(f"{src}: expected {what} with 9 numbers (3 x 3), found {m.size}")
    if not np.isfinite(m).all():
        raise InputError(f"{src}: expected {what} to be finite numbers, found {m.tolist()}")
    return m.reshape(3, 3)


def intrinsics_from_dict(d: Any, src: str = "<dict>") -> Intrinsics:
    if not isinstance(d, dict):
        raise InputError(f"{src}: expected a mapping with fx, fy, cx, cy (or Open3D's intrinsic_matrix), found {type(d).__name__}")
    scale = _num(d, ("depth_scale",), src, "")
    w, h = _num(d, ("width", "image_width"), src, ""), _num(d, ("height", "image_height"), src, "")
    if "intrinsic_matrix" in d:  # Open3D: column-major 3 × 3
        K = _matrix(d["intrinsic_matrix"], src, "intrinsic_matrix").T
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    elif isinstance(d.get("camera_matrix"), dict) and "data" in d["camera_matrix"]:  # ROS camera_info
        K = _matrix(d["camera_matrix"]["data"], src, "camera_matrix.data")
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    else:
        for sub in ("color", "intrinsics", "rgb"):
            if isinstance(d.get(sub), dict) and "fx" in d[sub]:
                inner = intrinsics_from_dict(d[sub], src)
                return replace(inner, width=inner.width if inner.width else (int(w) if w else None),
                               height=inner.height if inner.height else (int(h) if h else None),
                               depth_scale=inner.depth_scale or scale, source=src)
        fx, fy = _num(d, ("fx",), src, ""), _num(d, ("fy",), src, "")
        cx, cy = _num(d, ("cx", "ppx", "u0"), src, ""), _num(d, ("cy", "ppy", "v0"), src, "")
        missing = [k for k, v in (("fx", fx), ("fy", fy), ("cx/ppx", cx), ("cy/ppy", cy)) if v is None]
        if missing:
            raise InputError(f"{src}: expected intrinsics fields fx, fy, cx/ppx, cy/ppy, found {', '.join(missing)} missing")
    if not (fx > 0 and fy > 0):
        raise InputError(f"{src}: expected positive focal lengths, found fx={fx}, fy={fy}")
    # plausible camera models only: a focal length of 1e-300 or 1e308 px makes every point NaN or 0
    if not (F_RANGE[0] <= fx <= F_RANGE[1] and F_RANGE[0] <= fy <= F_RANGE[1]):
        raise InputError(f"{src}: expected focal lengths of {F_RANGE[0]:g} to {F_RANGE[1]:g} px, found fx={fx:g}, fy={fy:g}")
    if not (np.isfinite(cx) and np.isfinite(cy) and abs(cx) <= SIZE_MAX and abs(cy) <= SIZE_MAX):
        raise InputError(f"{src}: expected a principal point inside the image, found cx={cx:g}, cy={cy:g}")
    for name, v in (("width", w), ("height", h)):
        if v is not None and not (v == int(v) and 1 <= v <= SIZE_MAX):
            raise InputError(f"{src}: expected {name} to be an integer of 1 to {SIZE_MAX} px, found {v:g}")
    if scale is not None and not 0 < scale <= 1e7:
        raise InputError(f"{src}: expected depth_scale of (0, 1e7] units per metre, found {scale}")
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), int(w) if w else None, int(h) if h else None, scale, src)


def load_intrinsics(path: str | Path) -> Intrinsics:
    """Intrinsics from an Open3D/handpipe JSON, a DexYCB/RealSense YAML/JSON or a ROS camera_info YAML."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: expected an intrinsics file (JSON or YAML), found nothing there")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: expected a readable text file, found {e.__class__.__name__}") from None
    if path.suffix.lower() == ".json":
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise InputError.at(path, e.lineno, "JSON intrinsics", f"a syntax error ({e.msg})") from None
    else:
        d = _yaml_load(text, str(path))
    return intrinsics_from_dict(d, str(path))
