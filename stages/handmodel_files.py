"""Hand-model files: loading and validating ``schemas/hands/<name>.json`` (or a user's JSON/YAML, or a URDF).

Every error names the file and the field (``dexmart.json: field fingers[1].links[2].alpha: expected a
finite number, found 'x'``).  The kinematics the files describe are in ``handmodel``.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from handpipe.schemas import load_data_file, resource_dir
from handpipe.schemas.errors import InputError

from .handmodel import _ANGLE, _LENGTH, FINGER_NAMES, Chain, HandModel, HandModelError, Step, _compile, dh, is_finger_name, rot, trans


class _V:
    """Field-path aware validation helpers: every error names the file and the field."""

    def __init__(self, src: str):
        self.src = src

    def fail(self, path: str, expected: str, found: Any) -> HandModelError:
        f = repr(found)
        if len(f) > 60:
            f = f[:57] + "..."
        return HandModelError(f"{self.src}: field {path}: expected {expected}, found {f}")

    def get(self, d: Mapping, key: str, path: str, kind=None, default=...):
        if not isinstance(d, Mapping):
            raise self.fail(path, "an object", d)
        if key not in d:
            if default is ...:
                raise self.fail(f"{path}.{key}" if path else key, "a value (required field is missing)", None)
            return default
        v = d[key]
        p = f"{path}.{key}" if path else key
        if kind == "number":
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise self.fail(p, "a finite number", v)
            return float(v)
        if kind == "string":
            if not isinstance(v, str) or not v:
                raise self.fail(p, "a non-empty string", v)
            return v
        if kind == "list":
            if not isinstance(v, list):
                raise self.fail(p, "a list", v)
            return v
        if kind == "object":
            if not isinstance(v, Mapping):
                raise self.fail(p, "an object", v)
            return v
        return v


_TRANSFORM_OPS = {"tx", "ty", "tz", "rx", "ry", "rz"}


def _parse_transform(v: _V, spec: Any, path: str, L: float, A: float) -> np.ndarray:
    """A transform: list of [op, value] (ops tx ty tz in length units, rx ry rz in angle units, applied left to right),
    or {"matrix": 4x4 (translation in length units)}, or {"dh": {alpha, a, theta, d}}."""
    if spec is None:
        return np.eye(4)
    if isinstance(spec, Mapping) and "matrix" in spec:
        M = np.asarray(spec["matrix"], dtype=float) if _is_num_matrix(spec["matrix"]) else None
        if M is None or M.shape != (4, 4):
            raise v.fail(f"{path}.matrix", "a 4x4 list of numbers", spec["matrix"])
        Rm = M[:3, :3]
        if np.max(np.abs(Rm @ Rm.T - np.eye(3))) > 1e-6 or np.linalg.det(Rm) < 0:
            raise v.fail(f"{path}.matrix", "a rigid transform (orthonormal rotation, det +1)", M.tolist())
        M = M.copy()
        M[:3, 3] *= L
        return M
    if not isinstance(spec, list):
        raise v.fail(path, "a list of [op, value] pairs or {\"matrix\": 4x4}", spec)
    T = np.eye(4)
    for i, item in enumerate(spec):
        p = f"{path}[{i}]"
        if not (isinstance(item, list) and len(item) == 2 and item[0] in _TRANSFORM_OPS
                and isinstance(item[1], (int, float)) and not isinstance(item[1], bool)):
            raise v.fail(p, f"[op, number] with op one of {sorted(_TRANSFORM_OPS)}", item)
        op, val = item
        T = T @ (trans(**{op[1]: val * L}) if op[0] == "t" else rot(op[1], val * A))
    return T


def _is_num_matrix(m) -> bool:
    try:
        a = np.asarray(m, dtype=float)
    except (TypeError, ValueError):
        return False
    return np.all(np.isfinite(a))


def _coupling_map(v: _V, d: Mapping, names: list[str], L: float, A: float, types: dict[str, str],
                  where: str = "") -> dict[str, tuple[np.ndarray, float]]:
    """couplings: {chain_joint: {"terms": {indep: coeff}, "offset": x}} or {chain_joint: {indep: coeff}}."""
    out = {}
    raw = v.get(d, "couplings", where, "object", default={})
    for cj, spec in raw.items():
        p = f"{where + '.' if where else ''}couplings.{cj}"
        if not isinstance(spec, Mapping):
            raise v.fail(p, "an object {independent_joint: coefficient}", spec)
        terms = spec.get("terms", spec) if "terms" in spec else {k: val for k, val in spec.items() if k != "offset"}
        if not isinstance(terms, Mapping) or not terms:
            raise v.fail(f"{p}.terms", "a non-empty object {independent_joint: coefficient}", terms)
        row = np.zeros(len(names))
        for jn, c in terms.items():
            if jn not in names:
                raise v.fail(f"{p}.terms.{jn}", f"an independent joint name (one of {', '.join(names)})", jn)
            if isinstance(c, bool) or not isinstance(c, (int, float)):
                raise v.fail(f"{p}.terms.{jn}", "a number (coefficient)", c)
            row[names.index(jn)] = float(c)
        off = spec.get("offset", 0.0)
        if isinstance(off, bool) or not isinstance(off, (int, float)):
            raise v.fail(f"{p}.offset", "a number", off)
        unit = L if types.get(cj) == "prismatic" else A
        out[cj] = (row, float(off) * unit)
    return out


def _coupling_options(v: _V, d: Mapping, names: list[str], L: float, A: float, types: dict[str, str]) -> dict[str, dict[str, tuple[np.ndarray, float]]]:
    """coupling_options: {option: {"description": text, "couplings": {independent_joint: {indep: coeff}}}} —
    couplings a user of the model may switch on (``HandModel.with_couplings``), each coupled joint an independent
    joint that then follows the others (which must stay independent)."""
    out = {}
    for opt, spec in v.get(d, "coupling_options", "", "object", default={}).items():
        p = f"coupling_options.{opt}"
        if (not isinstance(spec, Mapping) or not isinstance(spec.get("description"), str) or not spec["description"].strip()
                or not isinstance(spec.get("couplings"), Mapping) or not spec["couplings"]):
            raise v.fail(p, "an object with a 'description' (text) and non-empty 'couplings'", spec)
        rows = _coupling_map(v, spec, names, L, A, types, where=p)
        for cj, (row, _) in rows.items():
            if cj not in names:
                raise v.fail(f"{p}.couplings.{cj}", f"an independent joint name (one of {', '.join(names)})", cj)
            for other in rows:
                if row[names.index(other)] != 0:
                    raise v.fail(f"{p}.couplings.{cj}.terms.{other}", "a joint this option leaves independent", other)
        out[opt] = rows
    return out


def hand_from_dict(d: Mapping[str, Any], source: str = "<dict>") -> HandModel:
    """Build (and validate) a HandModel from a parsed model file."""
    v = _V(source)
    name = v.get(d, "name", "", "string")
    units = v.get(d, "units", "", "object", default={"length": "m", "angle": "rad"})
    lu, au = units.get("length", "m"), units.get("angle", "rad")
    if lu not in _LENGTH:
        raise v.fail("units.length", f"one of {sorted(_LENGTH)}", lu)
    if au not in _ANGLE:
        raise v.fail("units.angle", f"one of {sorted(_ANGLE)}", au)
    L, A = _LENGTH[lu], _ANGLE[au]

    joints = v.get(d, "joints", "", "list")
    if not joints:
        raise v.fail("joints", "a non-empty list of {name, lower, upper}", joints)
    names, lower, upper, jtypes = [], [], [], []
    for i, j in enumerate(joints):
        p = f"joints[{i}]"
        n = v.get(j, "name", p, "string")
        if n in names:
            raise v.fail(f"{p}.name", "a unique joint name", n)
        t = v.get(j, "type", p, "string", default="revolute")
        if t not in ("revolute", "prismatic"):
            raise v.fail(f"{p}.type", "'revolute' or 'prismatic'", t)
        unit = L if t == "prismatic" else A
        lo, hi = v.get(j, "lower", p, "number") * unit, v.get(j, "upper", p, "number") * unit
        if lo > hi:
            raise v.fail(f"{p}.upper", f"a value >= lower ({v.get(j, 'lower', p)})", j["upper"])
        names.append(n)
        lower.append(lo)
        upper.append(hi)
        jtypes.append(t)

    fingers = v.get(d, "fingers", "", "list")
    if not fingers:
        raise v.fail("fingers", "a non-empty list of finger chains", fingers)
    # chain joint types (for offset units of couplings)
    ctypes: dict[str, str] = {}
    for fi, f in enumerate(fingers):
        for link in v.get(f, "links", f"fingers[{fi}]", "list"):
            if isinstance(link, Mapping) and link.get("joint"):
                ctypes[link["joint"]] = link.get("type", "revolute")
    couplings = _coupling_map(v, d, names, L, A, ctypes)
    options = _coupling_options(v, d, names, L, A, dict(zip(names, jtypes)))

    chains = []
    seen_f = set()
    for fi, f in enumerate(fingers):
        p = f"fingers[{fi}]"
        fname = v.get(f, "name", p, "string")
        if not is_finger_name(fname):  # a typo ('indx') would leave the finger out of retargeting without a word
            raise v.fail(f"{p}.name", f"a finger name ({FINGER_NAMES})", fname)
        if fname in seen_f:
            raise v.fail(f"{p}.name", "a unique finger name", fname)
        seen_f.add(fname)
        steps: list[Step] = [Step("M", _parse_transform(v, f.get("base"), f"{p}.base", L, A), scalable=False), Step("F")]
        cj_names: list[str] = []
        rows, offs = [], []
        links = v.get(f, "links", p, "list")
        if not links:
            raise v.fail(f"{p}.links", "a non-empty list of DH rows", links)
        for li, link in enumerate(links):
            lp = f"{p}.links[{li}]"
            alpha = v.get(link, "alpha", lp, "number", default=0.0) * A
            a = v.get(link, "a", lp, "number", default=0.0) * L
            theta = v.get(link, "theta", lp, "number", default=0.0) * A
            dd = v.get(link, "d", lp, "number", default=0.0) * L
            jn = link.get("joint")
            ltype = link.get("type", "revolute" if jn else "fixed")
            if ltype not in ("revolute", "prismatic", "fixed"):
                raise v.fail(f"{lp}.type", "'revolute', 'prismatic' or 'fixed'", ltype)
            if ltype == "fixed":
                if jn:
                    raise v.fail(f"{lp}.joint", "no joint on a fixed link", jn)
                # a fixed link is a DH row or an explicit transform (ops list / matrix)
                M = _parse_transform(v, link["transform"], f"{lp}.transform", L, A) if "transform" in link else dh(alpha, a, theta, dd)
                steps.append(Step("M", M))
            else:
                if not isinstance(jn, str) or not jn:
                    raise v.fail(f"{lp}.joint", "a joint name (independent joint or a coupled chain joint)", jn)
                if jn in couplings:
                    row, off = couplings[jn]
                elif jn in names:
                    row, off = np.eye(len(names))[names.index(jn)], 0.0
                else:
                    raise v.fail(f"{lp}.joint", f"an independent joint ({', '.join(names)}) or a key of 'couplings'", jn)
                if jn in names and jtypes[names.index(jn)] != ltype and jn not in couplings:
                    raise v.fail(f"{lp}.type", f"the type of joint {jn!r} ({jtypes[names.index(jn)]})", ltype)
                k = len(cj_names)
                cj_names.append(jn)
                rows.append(row)
                offs.append(off)
                if ltype == "revolute":  # theta = offset + q: Rz(offset)·Rz(q)·Tz(d)·Tx(a)·Rx(alpha)
                    steps += [Step("M", rot("z", theta)), Step("R", joint=k), Step("M", trans(z=dd) @ trans(x=a) @ rot("x", alpha))]
                else:                    # d = d0 + q: Tz(q)·Rz(theta)·Tz(d0)·Tx(a)·Rx(alpha)
                    steps += [Step("P", joint=k), Step("M", rot("z", theta) @ trans(z=dd) @ trans(x=a) @ rot("x", alpha))]
            steps.append(Step("F"))
        if f.get("tip") is not None:
            steps.append(Step("M", _parse_transform(v, f["tip"], f"{p}.tip", L, A)))
            steps.append(Step("F"))
        steps = steps[:-1]  # the final frame is the tip, added by _chain_fk
        chains.append(Chain(fname, _compile(steps), tuple(cj_names), np.array(rows).reshape(len(rows), len(names)),
                            np.array(offs, float), tip_link=str(f.get("tip_link", f"{fname}_tip"))))

    actuation = None
    if "actuation" in d:
        act = v.get(d, "actuation", "", "object")
        acts = v.get(act, "actuators", "actuation", "list")
        ajoints = v.get(act, "joints", "actuation", "list")
        for i, jn in enumerate(ajoints):
            if jn not in names:
                raise v.fail(f"actuation.joints[{i}]", f"an independent joint name ({', '.join(names)})", jn)
        M = act.get("matrix")
        if not _is_num_matrix(M) or np.asarray(M, float).shape != (len(ajoints), len(acts)):
            raise v.fail("actuation.matrix", f"a {len(ajoints)}x{len(acts)} matrix of numbers (joints x actuators)", M)
        actuation = {"actuators": list(acts), "joints": list(ajoints), "matrix": np.asarray(M, float),
                     "description": act.get("description", "")}

    for key in d:
        if key not in {"name", "description", "source", "units", "joints", "fingers", "couplings", "coupling_options", "actuation", "notes", "meta",
                       "$schema"}:
            raise v.fail(key, "a known top-level field (name, description, source, units, joints, fingers, couplings, coupling_options, "
                              "actuation, notes, meta)", key)
    return HandModel(name=name, joint_names=tuple(names), lower=np.array(lower), upper=np.array(upper), chains=tuple(chains),
                     joint_types=tuple(jtypes), description=str(d.get("description", "")), source=str(d.get("source", "")),
                     actuation=actuation, meta={"notes": d.get("notes", ""), "file": source, **dict(d.get("meta", {}))},
                     coupling_options=options)


def list_hands() -> list[str]:
    return sorted(p.stem for p in resource_dir("hands").glob("*.json") if not p.name.endswith(".map.json"))


def list_joint_maps() -> list[str]:
    """Shipped joint-to-joint mapping files (``schemas/hands/<source>_to_<robot>.map.json``)."""
    return sorted(p.name[: -len(".map.json")] for p in resource_dir("hands").glob("*.map.json"))


_CACHE: dict[str, HandModel] = {}


def load_hand(name_or_path: str | Path, tips: Mapping[str, str] | None = None, **urdf_kw) -> HandModel:
    """A shipped model by name (``human24``, ``dexmart``, ``modular3``, ``dexco``, …), a model JSON path, or a URDF path."""
    s = str(name_or_path)
    if s.lower().endswith(".urdf") or s.lower().endswith(".xml"):
        from .urdf_hand import load_urdf_hand
        return load_urdf_hand(s, tips=tips, **urdf_kw)
    if s in _CACHE:
        return _CACHE[s]
    f = load_data_file("hands", s, "hand", HandModelError)
    if f.shipped is None:
        return hand_from_dict(f.data, source=str(f.path))
    _CACHE[s] = hand_from_dict(f.data, source=f"schemas/hands/{s}.json")
    return _CACHE[s]


def read_joint_limits(path: str | Path) -> dict[str, tuple[float, float]]:
    """Joint limits in rad from a user file: JSON/YAML ``{"joint": [lower, upper], …}`` (through the one
    data-file reader) or CSV with columns joint, lower, upper."""
    from handpipe.schemas import read_data_file

    path = Path(path)
    out: dict[str, tuple[float, float]] = {}
    if path.suffix.lower() == ".csv":
        import pandas as pd

        if not path.is_file():
            raise InputError(f"{path}: expected a joint limits file, found nothing there")
        df = pd.read_csv(path)
        for c in ("joint", "lower", "upper"):
            if c not in df.columns:
                raise InputError.at(path, 1, "CSV columns joint, lower, upper (rad)", f"columns {list(df.columns)}")
        for j, lo, hi in zip(df["joint"].astype(str), df["lower"], df["upper"]):
            out[j] = (float(lo), float(hi))
    else:
        d = read_data_file(path, "joint limits ({joint: [lower, upper]} in rad)")
        if not isinstance(d, dict):
            raise InputError.at(path, None, "an object {joint: [lower, upper]} in rad", type(d).__name__)
        for j, v in d.items():
            if not (isinstance(v, (list, tuple)) and len(v) == 2):
                raise InputError.at(path, None, f"[lower, upper] for joint {j!r}", repr(v))
            out[str(j)] = (float(v[0]), float(v[1]))
    for j, (a, b) in out.items():
        if not (a <= b):
            raise InputError.at(path, None, f"lower <= upper for joint {j!r}", f"{a} > {b}")
    return out
