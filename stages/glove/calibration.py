"""Calibration raw CyberGlove readings -> angles (rad), per sensor of a layout.

Three models, all vectorised over frames (``raw`` is ``(n, n_sensors)``):

* ``GainOffsetCalibration``: ``angle = gain * (raw - offset)`` (invertible);
* ``PointMapCalibration``: piecewise-linear through (raw, angle) points per
  sensor, linear extrapolation along the end segments (Shadow
  ``right_cyberglove.yaml`` / ``cyberglove.cal``; invertible when monotone);
* ``MatrixCalibration``: ``q = M @ raw + b`` (GraspIt! ``calibration_*.txt``),
  a full linear map that can model cross-talk between sensors.

``load_calibration(path, layout)`` detects the file format (see
``schemas/gloves/calibration_formats.md``) and returns a calibration whose
input columns are the layout's sensors, in layout order.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from handpipe.schemas.errors import InputError

from .layouts import Layout

# Shadow's raw values are normalised readings raw/254: every machine-written one in their files is k/254.
SHADOW_RAW_SCALE = 254.0
_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}


def _unit_factor(unit: str, source: str) -> float:
    if unit not in _UNITS:
        raise InputError(f"{source}: field 'unit': expected 'rad' or 'deg', found {unit!r}")
    return _UNITS[unit]


class Calibration:
    """Base class: ``sensors`` names the raw input columns, in order."""

    model = "base"
    sensors: tuple[str, ...]
    outputs: tuple[str, ...]

    def apply(self, raw: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def invert(self, angles: np.ndarray) -> np.ndarray:
        raise NotImplementedError(f"{self.model} calibration is not invertible")

    def to_dict(self) -> dict[str, Any]:  # pragma: no cover - abstract
        raise NotImplementedError

    def save(self, path: Path | str) -> None:
        """Write the handpipe native JSON format (read back by ``load_calibration``)."""
        Path(path).write_text(json.dumps({"kind": "glove_calibration", "version": 1, **self.to_dict()}, indent=1) + "\n")

    def reorder(self, sensors: Sequence[str]) -> "Calibration":  # pragma: no cover - abstract
        raise NotImplementedError

    def _check_shape(self, raw: np.ndarray) -> np.ndarray:
        raw = np.asarray(raw)
        if raw.ndim != 2 or raw.shape[1] != len(self.sensors):
            raise InputError(f"calibration: expected raw values of shape (n, {len(self.sensors)}), found {raw.shape}")
        return raw


@dataclass
class IdentityCalibration(Calibration):
    """Values are already angles (``unit`` rad or deg)."""

    sensors: tuple[str, ...]
    unit: str = "rad"
    model = "identity"

    @property
    def outputs(self) -> tuple[str, ...]:
        return self.sensors

    def apply(self, raw: np.ndarray) -> np.ndarray:
        raw = self._check_shape(raw)
        f = _UNITS[self.unit]
        return raw.astype(np.float64) * f if f != 1.0 else raw.astype(np.float64, copy=False)

    def invert(self, angles: np.ndarray) -> np.ndarray:
        return np.asarray(angles, dtype=np.float64) / _UNITS[self.unit]

    def to_dict(self) -> dict[str, Any]:
        return {"model": "identity", "unit": self.unit, "sensors": list(self.sensors)}

    def reorder(self, sensors: Sequence[str]) -> "IdentityCalibration":
        return IdentityCalibration(tuple(sensors), self.unit)


@dataclass
class GainOffsetCalibration(Calibration):
    sensors: tuple[str, ...]
    gain: np.ndarray      # rad per raw count
    offset: np.ndarray    # raw counts
    model = "gain_offset"

    def __post_init__(self) -> None:
        self.gain = np.asarray(self.gain, dtype=np.float64).reshape(-1)
        self.offset = np.asarray(self.offset, dtype=np.float64).reshape(-1)
        if not (len(self.gain) == len(self.offset) == len(self.sensors)):
            raise InputError(f"gain/offset calibration: expected {len(self.sensors)} gains and offsets, found {len(self.gain)} and {len(self.offset)}")

    @property
    def outputs(self) -> tuple[str, ...]:
        return self.sensors

    def apply(self, raw: np.ndarray) -> np.ndarray:
        raw = self._check_shape(raw)
        out = np.empty(raw.shape, dtype=np.float64)
        np.subtract(raw, self.offset, out=out)   # casts uint8 on the fly: no extra copy
        out *= self.gain
        return out

    def invert(self, angles: np.ndarray) -> np.ndarray:
        if np.any(self.gain == 0):
            raise ValueError("gain/offset calibration with a zero gain is not invertible")
        return np.asarray(angles, dtype=np.float64) / self.gain + self.offset

    def to_dict(self) -> dict[str, Any]:
        return {"model": "gain_offset", "unit": "rad", "sensors": list(self.sensors),
                "gain": self.gain.tolist(), "offset": self.offset.tolist()}

    def reorder(self, sensors: Sequence[str]) -> "GainOffsetCalibration":
        idx = [self.sensors.index(s) for s in sensors]
        return GainOffsetCalibration(tuple(sensors), self.gain[idx], self.offset[idx])


@dataclass
class PointMapCalibration(Calibration):
    """Per sensor, (raw/raw_scale, angle) points; angles in ``unit``."""

    sensors: tuple[str, ...]
    points: list[np.ndarray]   # per sensor (k, 2): normalised raw, angle (unit)
    unit: str = "deg"
    raw_scale: float = 1.0
    model = "point_map"
    _lut: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        pts = []
        for name, p in zip(self.sensors, self.points):
            p = np.asarray(p, dtype=np.float64).reshape(-1, 2)
            if len(p) < 2:
                raise InputError(f"point-map calibration: sensor {name!r}: expected at least 2 points, found {len(p)}")
            p = p[np.argsort(p[:, 0], kind="stable")]
            if np.any(np.diff(p[:, 0]) == 0):
                raise InputError(f"point-map calibration: sensor {name!r}: expected distinct raw values, found duplicates {p[:, 0].tolist()}")
            pts.append(p)
        self.points = pts
        _unit_factor(self.unit, "point-map calibration")

    @property
    def outputs(self) -> tuple[str, ...]:
        return self.sensors

    @staticmethod
    def _interp(x: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        # piecewise linear, extrapolating along the first/last segment
        i = np.clip(np.searchsorted(xs, x), 1, len(xs) - 1)
        x0, x1, y0, y1 = xs[i - 1], xs[i], ys[i - 1], ys[i]
        return y0 + (x - x0) * ((y1 - y0) / (x1 - x0))

    def _apply_float(self, raw: np.ndarray) -> np.ndarray:
        f = _UNITS[self.unit]
        out = np.empty(raw.shape, dtype=np.float64)
        for j, p in enumerate(self.points):  # loop over sensors, vectorised over frames
            out[:, j] = self._interp(raw[:, j] / self.raw_scale, p[:, 0], p[:, 1] * f)
        return out

    def apply(self, raw: np.ndarray) -> np.ndarray:
        raw = self._check_shape(raw)
        if raw.dtype == np.uint8:
            # 8-bit readings: a 256-entry lookup table per sensor is exact and fast
            if self._lut is None:
                grid = np.repeat(np.arange(256, dtype=np.float64)[:, None], len(self.sensors), axis=1)
                self._lut = np.ascontiguousarray(self._apply_float(grid).T)  # (k, 256)
            return np.take_along_axis(self._lut, raw.T.astype(np.intp), axis=1).T.copy()
        return self._apply_float(raw.astype(np.float64, copy=False))

    def invert(self, angles: np.ndarray) -> np.ndarray:
        angles = np.asarray(angles, dtype=np.float64)
        f = _UNITS[self.unit]
        out = np.empty(angles.shape, dtype=np.float64)
        for j, (name, p) in enumerate(zip(self.sensors, self.points)):
            d = np.diff(p[:, 1])
            if not (np.all(d > 0) or np.all(d < 0)):
                raise ValueError(f"point-map calibration: sensor {name!r} is not monotone, cannot invert")
            q = p[np.argsort(p[:, 1])]
            out[:, j] = self._interp(angles[:, j], q[:, 1] * f, q[:, 0]) * self.raw_scale
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"model": "point_map", "unit": self.unit, "raw_scale": self.raw_scale,
                "points": {s: p.tolist() for s, p in zip(self.sensors, self.points)}}

    def reorder(self, sensors: Sequence[str]) -> "PointMapCalibration":
        idx = [self.sensors.index(s) for s in sensors]
        return PointMapCalibration(tuple(sensors), [self.points[i] for i in idx], self.unit, self.raw_scale)


@dataclass
class MatrixCalibration(Calibration):
    """``q = M @ raw + b``: ``inputs`` raw sensors -> ``outputs`` angles (unit)."""

    sensors: tuple[str, ...]
    matrix: np.ndarray          # (n_out, n_in)
    intercept: np.ndarray       # (n_out,)
    outputs: tuple[str, ...] = ()
    unit: str = "rad"
    model = "matrix"

    def __post_init__(self) -> None:
        self.matrix = np.atleast_2d(np.asarray(self.matrix, dtype=np.float64))
        self.intercept = np.asarray(self.intercept, dtype=np.float64).reshape(-1)
        n_out, n_in = self.matrix.shape
        if n_in != len(self.sensors) or len(self.intercept) != n_out:
            raise InputError(f"matrix calibration: expected a {n_out} x {len(self.sensors)} matrix and {n_out} intercepts, "
                             f"found {self.matrix.shape} and {len(self.intercept)}")
        if not self.outputs:
            self.outputs = self.sensors if n_out == n_in else tuple(f"dof_{i + 1}" for i in range(n_out))
        _unit_factor(self.unit, "matrix calibration")

    def apply(self, raw: np.ndarray) -> np.ndarray:
        raw = self._check_shape(raw)
        f = _UNITS[self.unit]
        out = raw.astype(np.float64, copy=False) @ (self.matrix.T * f)
        out += self.intercept * f
        return out

    def invert(self, angles: np.ndarray) -> np.ndarray:
        a = np.asarray(angles, dtype=np.float64) / _UNITS[self.unit] - self.intercept
        return a @ np.linalg.pinv(self.matrix).T

    def to_dict(self) -> dict[str, Any]:
        return {"model": "matrix", "unit": self.unit, "inputs": list(self.sensors), "outputs": list(self.outputs),
                "matrix": self.matrix.tolist(), "intercept": self.intercept.tolist()}

    def reorder(self, sensors: Sequence[str]) -> "MatrixCalibration":
        idx = [self.sensors.index(s) for s in sensors]
        return MatrixCalibration(tuple(sensors), self.matrix[:, idx], self.intercept, self.outputs, self.unit)


# --- loading -------------------------------------------------------------------------

def _line_of(text: str, needle: str) -> int | None:
    pos = text.find(needle)
    return None if pos < 0 else text.count("\n", 0, pos) + 1


def _resolve_names(names: Sequence[str], layout: Layout, path: Path, text: str) -> list[str]:
    out = []
    for n in names:
        r = layout.resolve(str(n))
        if r is None:
            raise InputError.at(path, _line_of(text, str(n)), f"a sensor name of layout {layout.name} (e.g. {layout.sensors[0]!r}, GraspDB 'T-TMCJ' or Shadow 'G_ThumbRotate')",
                                f"unknown sensor {n!r}", "fix the name or give the right `layout`", param="layout")
        out.append(r)
    dup = {n for n in out if out.count(n) > 1}
    if dup:
        raise InputError.at(path, _line_of(text, sorted(dup)[0]), "each sensor calibrated once", f"duplicate sensor {sorted(dup)[0]!r}")
    return out


def _for_layout(cal: Calibration, layout: Layout, path: Path, text: str) -> Calibration:
    """Restrict/reorder to the layout's active sensors; every active sensor must be calibrated."""
    if isinstance(cal, MatrixCalibration) and len(cal.sensors) != layout.n_sensors and set(cal.sensors) != set(layout.sensors):
        # a matrix must consume exactly the glove's raw channels
        missing = [s for s in layout.sensors if s not in cal.sensors]
        raise InputError.at(path, None, f"a matrix over the {layout.n_sensors} sensors of {layout.name}",
                            f"{len(cal.sensors)} inputs" + (f" (missing {missing[:3]})" if missing else ""))
    missing = [s for s in layout.sensors if s not in cal.sensors]
    if missing:
        raise InputError.at(path, None, f"a calibration for every sensor of layout {layout.name}",
                            f"no entry for {', '.join(missing)}", "add them or choose a smaller `layout`", param="layout")
    return cal.reorder(layout.sensors)


def _load_native(path: Path, text: str, layout: Layout) -> Calibration:
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError.at(path, e.lineno, "a JSON calibration", f"invalid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from e
    if d.get("kind") != "glove_calibration":
        raise InputError.at(path, 1, "'kind': 'glove_calibration'", repr(d.get("kind")))
    model = d.get("model")
    try:
        if model == "identity":
            return IdentityCalibration(tuple(_resolve_names(d["sensors"], layout, path, text)), d.get("unit", "rad"))
        if model == "gain_offset":
            f = _unit_factor(d.get("unit", "rad"), str(path))
            return GainOffsetCalibration(tuple(_resolve_names(d["sensors"], layout, path, text)),
                                         np.asarray(d["gain"], dtype=float) * f, d["offset"])
        if model == "point_map":
            names = list(d["points"])
            return PointMapCalibration(tuple(_resolve_names(names, layout, path, text)),
                                       [d["points"][n] for n in names], d.get("unit", "deg"), float(d.get("raw_scale", 1.0)))
        if model == "matrix":
            return MatrixCalibration(tuple(_resolve_names(d["inputs"], layout, path, text)), d["matrix"], d["intercept"],
                                     tuple(d.get("outputs", ())), d.get("unit", "rad"))
    except KeyError as e:
        raise InputError.at(path, None, f"field {e.args[0]!r} in a {model} calibration", "it missing") from e
    raise InputError.at(path, _line_of(text, '"model"'), "'model' one of identity, gain_offset, point_map, matrix", repr(model))


def _load_shadow_yaml(path: Path, text: str, layout: Layout) -> Calibration:
    import yaml

    try:
        d = yaml.safe_load(text)
    except yaml.YAMLError as e:
        line = getattr(getattr(e, "problem_mark", None), "line", None)
        raise InputError.at(path, None if line is None else line + 1, "a Shadow cyberglove YAML calibration", f"invalid YAML ({e})") from e
    if not isinstance(d, dict) or "cyberglove_calibration" not in d:
        raise InputError.at(path, 1, "a mapping with key 'cyberglove_calibration'", f"{type(d).__name__}")
    names, pts = [], []
    for i, entry in enumerate(d["cyberglove_calibration"]):
        if not (isinstance(entry, list) and len(entry) == 2 and isinstance(entry[1], list)):
            raise InputError.at(path, None, "[sensor_name, [[raw, degrees], ...]] entries", f"entry #{i + 1} = {entry!r}")
        names.append(str(entry[0]))
        pts.append(entry[1])
    return PointMapCalibration(tuple(_resolve_names(names, layout, path, text)), pts, "deg", SHADOW_RAW_SCALE)


def _load_shadow_xml(path: Path, text: str, layout: Layout) -> Calibration:
    import xml.etree.ElementTree as ET

    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise InputError.at(path, e.position[0], "a Shadow cyberglove.cal XML calibration", f"invalid XML ({e})") from e
    names, pts = [], []
    for j in root.iter("Joint"):
        name = j.get("name")
        if name is None:
            raise InputError.at(path, None, "<Joint name=...>", "a Joint without a name")
        p = []
        for c in j.iter("calib"):
            try:
                p.append((float(c.get("raw_value")), float(c.get("calibrated_value"))))
            except (TypeError, ValueError) as e:
                raise InputError.at(path, _line_of(text, f'"{name}"'), "numeric raw_value and calibrated_value", f"{c.attrib}") from e
        names.append(name)
        pts.append(p)
    if not names:
        raise InputError.at(path, None, "<Joint> elements", "none")
    return PointMapCalibration(tuple(_resolve_names(names, layout, path, text)), pts, "deg", SHADOW_RAW_SCALE)


def _load_graspit(path: Path, text: str, layout: Layout) -> Calibration:
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]
    try:
        n_out, n_in = (int(v) for v in lines[0][1].split())
    except (ValueError, IndexError) as e:
        raise InputError.at(path, lines[0][0] if lines else 1, "a first line 'n_dof n_sensors' (GraspIt! calibration)",
                            repr(lines[0][1] if lines else "")) from e
    vals: list[float] = []
    for no, ln in lines[1:]:
        for tok in ln.split():
            try:
                vals.append(float(tok))
            except ValueError as e:
                raise InputError.at(path, no, "a number", repr(tok)) from e
    if len(vals) != n_out * n_in + n_out:
        raise InputError.at(path, lines[-1][0], f"{n_out} x {n_in} slopes + {n_out} intercepts = {n_out * n_in + n_out} numbers", f"{len(vals)}")
    m = np.asarray(vals[: n_out * n_in]).reshape(n_out, n_in)
    b = np.asarray(vals[n_out * n_in:])
    if n_in < layout.n_sensors:
        raise InputError.at(path, lines[0][0], f"at least the {layout.n_sensors} sensors of {layout.name} as inputs", f"{n_in}")
    # GraspIt! counts raw channels in CyberGlove byte order; use the glove's active slots
    if n_in >= 23:
        m = m[:, layout.active_slots]
    else:
        m = m[:, : layout.n_sensors]
    return MatrixCalibration(layout.sensors, m, b, tuple(f"dof_{i + 1}" for i in range(n_out)) if n_out != layout.n_sensors else (), "rad")


def load_calibration(path: Path | str, layout: Layout) -> Calibration:
    """Read a calibration file (native JSON, Shadow YAML/XML, GraspIt! matrix) for ``layout``."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError.at(path, None, "a readable calibration text file", f"{type(e).__name__}: {e}") from e
    if not text.strip():
        raise InputError.at(path, None, "a calibration", "an empty file")
    head = text.lstrip()[:200]
    suffix = path.suffix.lower()
    try:
        if suffix == ".json" or (head.startswith("{") and '"kind"' in head):
            cal = _load_native(path, text, layout)
        elif suffix in (".yaml", ".yml") or "cyberglove_calibration" in head:
            cal = _load_shadow_yaml(path, text, layout)
        elif suffix in (".cal", ".xml") or head.startswith("<"):
            cal = _load_shadow_xml(path, text, layout)
        elif re.match(r"^\s*\d+\s+\d+\s*$", text.lstrip().splitlines()[0]):
            cal = _load_graspit(path, text, layout)
        else:
            # the content of a file of unknown kind is not quoted (it may be any file on the machine)
            raise InputError.at(path, 1, "a calibration file (.json native, Shadow .yaml/.cal, GraspIt! .txt)", "a file of unknown kind")
        return _for_layout(cal, layout, path, text)
    except InputError as e:
        # the calibration models check their own content ("matrix calibration: expected a 22 x 21 matrix ..."):
        # every message names the file
        if str(e).startswith(str(path)):
            raise
        raise InputError(f"{path}: {e}", param=e.param) from e
