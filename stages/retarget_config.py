"""Retargeting configs: the per-robot parameters of the position, vector and DexPilot objectives.

Data, not code: shipped as ``schemas/retarget/<robot>.json`` for every shipped hand model, written beside a
URDF (``<urdf stem>.retarget.json``) by ``handpipe hands add``, generated from the fingers of any other hand
(``default_config``), and overridden by a user's YAML/JSON file (``--config``; its fields replace the defaults,
objects merged key by key).  Every file is validated on load; errors name the file and the field.

Points.  Robot points: ``palm`` (the hand-frame origin), ``<finger>_tip``, ``<finger>_base`` (where the finger's
own part starts, fixed in the palm) and ``<finger>_joint<k>`` (the origin of the finger's k-th chain joint, 0 =
the first).  Human points: ``wrist`` and the canonical 21-keypoint names (``thumb_cmc``, ``index_mcp``,
``…_pip``, ``…_dip``, ``thumb_ip``, ``<finger>_tip``); fingertip tables give ``wrist`` (their origin) and the
tips, a 21-keypoint table all of them.
"""
from __future__ import annotations

import copy
import math
import re
from pathlib import Path
from typing import Any, Mapping

from handpipe.schemas import read_data_file
from handpipe.schemas.errors import InputError

from .handmodel import HandModel
from .ik import Point, VectorTask

OBJECTIVES = ("position", "vector", "dexpilot")
FINGERS = ("thumb", "index", "middle", "ring", "little")
_HUMAN = re.compile(r"^(wrist|thumb_(cmc|mcp|ip|tip)|(index|middle|ring|little)_(mcp|pip|dip|tip))$")
_ROBOT = re.compile(r"^(palm|(?P<f>[A-Za-z0-9]+)_(?P<k>tip|base|joint(?P<i>\d+)))$")

# DexPilot defaults as published (Handa et al. 2020) and as dex-retargeting ships them
DEXPILOT_DEFAULTS = {"scaling": "auto", "huber_delta": 0.03, "project_dist": 0.03, "escape_dist": 0.05,
                     "eta1": 1e-4, "eta2": 0.03, "pinch_weight": 200.0, "pair_weight": 400.0, "wrist_weight": "auto",
                     "step_weight": 3.0, "max_iter": 20}
# Defaults of a hand without a config file (any URDF hand).  The vector objectives' residuals stay large where the
# hands differ (Huber's linear part), so their step terms are weighted higher than position's.  Measured on the
# 10,000-frame Allegro/Shadow benchmark (bench/bench_retarget.py, docs/retargeting.md): vector 0.1 → 1.0 takes
# Allegro's joint jumps > 0.1 rad from 24 to 1 and Shadow's from 658 to 27 at +0.01 / +0.02 mm objective error.
# Per-hand values live in the hands' own configs (schemas/retarget/<robot>.json).
VECTOR_DEFAULTS = {"scaling": "auto", "huber_delta": 0.02, "step_weight": 1.0, "max_iter": 10}
SMOOTHING_DEFAULTS = {"step_weight": 0.01, "chunk": 512, "max_iter": 10}
_TOP = {"robot", "description", "tips", "smoothing", "vector", "dexpilot", "urdf", "$schema"}


def default_config(hand: HandModel) -> dict[str, Any]:
    """The config a hand gets without a file: palm → fingertip vectors following wrist → fingertip (scaled),
    DexPilot over its fingers (thumb first), the default smoothing."""
    fingers = [f for f in FINGERS if f in hand.fingers]
    cfg: dict[str, Any] = {
        "robot": hand.name,
        "description": f"generated from the fingers of {hand.name} ({', '.join(fingers)})",
        "smoothing": dict(SMOOTHING_DEFAULTS),
        "vector": {**VECTOR_DEFAULTS,
                   "vectors": [{"origin": "palm", "task": f"{f}_tip", "human": ["wrist", f"{f}_tip"], "weight": 1.0}
                               for f in fingers]},
        "dexpilot": {**DEXPILOT_DEFAULTS, "fingers": fingers},
    }
    if hand.meta.get("tips"):
        cfg["tips"] = dict(hand.meta["tips"])
    return cfg


def config_path_for(hand: HandModel) -> Path | None:
    """Where the hand's own config lives: shipped (schemas/retarget/<name>.json) or beside its model file."""
    from handpipe.schemas import resource_dir

    src = hand.meta.get("file") or hand.source
    if src and not str(src).startswith("schemas/"):
        p = Path(src)
        return p.with_name(p.stem + ".retarget.json")
    return resource_dir("retarget") / f"{hand.name}.json"


def shipped_urdf_config(hand: HandModel) -> Path | None:
    """A URDF hand without a config beside it: the shipped config of a well-known URDF of that name
    (``schemas/retarget/<urdf stem>.json`` with ``"urdf": true``, e.g. the dex-urdf Allegro and Shadow hands:
    step weights measured on bench/bench_retarget.py), else None."""
    import json

    from handpipe.schemas import resource_dir

    src = str(hand.meta.get("file") or hand.source or "")
    if not src.lower().endswith((".urdf", ".xml")):
        return None
    p = resource_dir("retarget") / f"{Path(src).stem}.json"
    try:
        return p if p.exists() and json.loads(p.read_text()).get("urdf") is True else None
    except json.JSONDecodeError:
        return None


def starting_config(hand: HandModel) -> tuple[dict[str, Any], Path | None, dict[str, Any]]:
    """The config ``hands add`` writes beside a URDF: the generated defaults, over them the shipped config of a
    well-known URDF of that name when there is one (``shipped_urdf_config``: its measured values, which a file
    beside the URDF would otherwise hide from then on), the hand's tips; the shipped file used (or None) and the
    fields taken from it (``{"smoothing.step_weight": 0.3, ...}``)."""
    cfg = default_config(hand)
    shipped = shipped_urdf_config(hand)
    taken: dict[str, Any] = {}
    if shipped is not None:
        over = validate(_read(shipped), hand, str(shipped), partial=True)
        over = {k: v for k, v in over.items() if k not in ("urdf", "tips", "robot", "description")}
        cfg = _merge(cfg, over)
        for k, v in over.items():
            taken.update({f"{k}.{kk}": vv for kk, vv in v.items()} if isinstance(v, Mapping) else {k: v})
    return validate(cfg, hand, str(shipped or "(defaults)")), shipped, taken


def _merge(base: dict, over: Mapping) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def _read(path: Path) -> dict:
    d = read_data_file(path, "retargeting config")
    if not isinstance(d, dict):
        raise InputError(f"{path}: expected a mapping of config fields, found {type(d).__name__}")
    return d


def load_joint_map(path: str | Path | None, robot: HandModel) -> tuple[dict, str]:
    """A joint-to-joint mapping file (``path``, or the shipped ``schemas/hands/human24_to_<robot>.map.json``):
    robot joint → {terms: {human24 joint: coefficient}, offset (rad)}, validated; and where it was read."""
    from handpipe.schemas import HUMAN24_JOINTS, load_data_file

    if path is None:
        try:
            f = load_data_file("hands", f"human24_to_{robot.name}.map", "joint map")
        except InputError:
            raise InputError(f"`map`: expected a joint-map file for method='joint-map' (no shipped human24 → {robot.name} "
                             "mapping; see schemas/hands/human24_to_dexmart.map.json for the format)", param=("map", "method")) from None
    else:
        f = load_data_file("hands", Path(path), "joint map")
    d, p = f.data, f.path
    A = math.pi / 180 if d.get("units", {}).get("angle", "rad") == "deg" else 1.0
    m = d.get("map")
    if not isinstance(m, dict) or not m:
        raise InputError(f"{p}: field map: expected an object robot_joint -> {{terms: {{human_joint: coefficient}}, offset}}, found {m!r}")
    out = {}
    for rj, spec in m.items():
        if rj not in robot.joint_names:
            raise InputError(f"{p}: field map.{rj}: expected a joint of {robot.name} ({', '.join(robot.joint_names)}), found {rj!r}")
        terms = spec.get("terms", {}) if isinstance(spec, dict) else None
        if not isinstance(terms, dict):
            raise InputError(f"{p}: field map.{rj}.terms: expected an object human_joint -> coefficient, found {terms!r}")
        for hj, c in terms.items():
            if hj not in HUMAN24_JOINTS:
                raise InputError(f"{p}: field map.{rj}.terms.{hj}: expected a human24 joint name, found {hj!r}")
            if isinstance(c, bool) or not isinstance(c, (int, float)):
                raise InputError(f"{p}: field map.{rj}.terms.{hj}: expected a number, found {c!r}")
        out[rj] = {"terms": terms, "offset": float(spec.get("offset", 0.0)) * A}
    return out, str(p)


def load_config(hand: HandModel, user: str | Path | None = None) -> dict[str, Any]:
    """The validated config of ``hand``: default ← the hand's own file (if any) ← the user's file (if given)."""
    cfg = default_config(hand)
    srcs = ["(defaults)"]
    own = config_path_for(hand)
    if own is not None and not own.exists():
        own = shipped_urdf_config(hand)
    if own is not None and own.exists():
        cfg = _merge(cfg, validate(_read(own), hand, str(own), partial=True))
        srcs.append(str(own))
    if user is not None:
        p = Path(user)
        cfg = _merge(cfg, validate(_read(p), hand, str(p), partial=True))
        srcs.append(str(p))
    cfg = validate(cfg, hand, " ← ".join(srcs))
    cfg["sources"] = srcs
    return cfg


def _num(src, path, v, lo=0.0, strict=True, allow_auto=False):
    if allow_auto and v == "auto":
        return v
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v > lo if strict else v >= lo):
        want = f"a number {'>' if strict else '>='} {lo:g}" + (" or \"auto\"" if allow_auto else "")
        raise InputError(f"{src}: field {path}: expected {want}, found {v!r}")
    return float(v)


def _smooth_field(src, path, k, v):
    if k == "step_weight":
        _num(src, path, v, strict=False)
    elif isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise InputError(f"{src}: field {path}: expected a positive whole number, found {v!r}")


def _section(src, d: Mapping, name: str, expected: str = "an object") -> Mapping:
    """The config section ``name`` (an object; empty when absent)."""
    v = d.get(name, {})
    if not isinstance(v, Mapping):
        raise InputError(f"{src}: field {name}: expected {expected}, found {v!r}")
    return v


def smoothing_for(cfg: Mapping, objective: str) -> dict:
    """step_weight, chunk, max_iter of one objective: its own section's values over the smoothing section's."""
    sm = dict(cfg.get("smoothing", SMOOTHING_DEFAULTS))
    for k in ("step_weight", "max_iter"):
        if objective in cfg and k in cfg[objective]:
            sm[k] = cfg[objective][k]
    return {**SMOOTHING_DEFAULTS, **sm}


def robot_point(spec: str, hand: HandModel, src: str = "", path: str = "") -> Point:
    m = _ROBOT.match(spec) if isinstance(spec, str) else None
    if not m:
        raise InputError(f"{src}: field {path}: expected a robot point (palm, FINGER_tip, FINGER_base, FINGER_jointK), "
                         f"found {spec!r}")
    if spec == "palm":
        return Point("palm")
    f = m.group("f")
    if f not in hand.fingers:
        raise InputError(f"{src}: field {path}: expected a finger of {hand.name} ({', '.join(hand.fingers)}), found {f!r}")
    if m.group("i") is not None:
        k, n = int(m.group("i")), len(hand.chain(f).joint_names)
        if k >= n:
            raise InputError(f"{src}: field {path}: {f} has chain joints 0..{n - 1}, found {spec!r}")
        return Point("joint", f, k)
    return Point(m.group("k"), f)


def validate(d: Mapping, hand: HandModel, src: str, partial: bool = False) -> dict:
    """Check every field (types, ranges, point names against ``hand``); ``partial``: an override file, whose
    missing fields come from the defaults."""
    for k in d:
        if k not in _TOP and k != "sources":
            raise InputError(f"{src}: field {k}: expected one of {', '.join(sorted(_TOP - {'$schema'}))}, found {k!r}")
    if "urdf" in d and not isinstance(d["urdf"], bool):
        raise InputError(f"{src}: field urdf: expected true or false (a shipped config of a URDF hand), found {d['urdf']!r}")
    out = dict(d)
    for k, v in _section(src, d, "smoothing", "an object {step_weight, chunk}").items():
        if k in ("step_weight", "chunk", "max_iter"):
            _smooth_field(src, f"smoothing.{k}", k, v)
        else:
            raise InputError(f"{src}: field smoothing.{k}: expected step_weight, chunk or max_iter, found {k!r}")
    tips = d.get("tips")
    if tips is not None and (not isinstance(tips, Mapping) or not all(isinstance(v, str) for v in tips.values())):
        raise InputError(f"{src}: field tips: expected an object finger -> link name, found {tips!r}")
    for f in tips or {}:
        if f not in FINGERS:
            raise InputError(f"{src}: field tips.{f}: expected a human finger name ({', '.join(FINGERS)}), found {f!r}")
    for k, v in _section(src, d, "vector").items():
        if k == "scaling":
            _num(src, "vector.scaling", v, allow_auto=True)
        elif k == "huber_delta":
            _num(src, "vector.huber_delta", v)
        elif k in ("step_weight", "max_iter"):
            _smooth_field(src, f"vector.{k}", k, v)
        elif k == "vectors":
            if not isinstance(v, list) or not v:
                raise InputError(f"{src}: field vector.vectors: expected a non-empty list of vectors, found {v!r}")
            for i, e in enumerate(v):
                p = f"vector.vectors[{i}]"
                if not isinstance(e, Mapping) or not {"origin", "task", "human"} <= set(e):
                    raise InputError(f"{src}: field {p}: expected {{origin, task, human: [from, to], weight}}, found {e!r}")
                robot_point(e["origin"], hand, src, p + ".origin")
                robot_point(e["task"], hand, src, p + ".task")
                hp = e["human"]
                if not (isinstance(hp, list) and len(hp) == 2 and all(isinstance(x, str) and _HUMAN.match(x) for x in hp)):
                    raise InputError(f"{src}: field {p}.human: expected [from, to] human points (wrist, thumb_tip, index_mcp, ...), found {hp!r}")
                if "weight" in e:
                    _num(src, p + ".weight", e["weight"], strict=False)
        else:
            raise InputError(f"{src}: field vector.{k}: expected scaling, huber_delta, step_weight, max_iter or vectors, found {k!r}")
    dp = _section(src, d, "dexpilot")
    for k, v in dp.items():
        if k == "fingers":
            # the thumb first: DexPilot's vectors pair it with every other finger (Handa et al.)
            if not (isinstance(v, list) and len(v) >= 2 and all(f in hand.fingers for f in v) and len(set(v)) == len(v)
                    and (v[0] == "thumb" or "thumb" not in hand.fingers)):
                raise InputError(f"{src}: field dexpilot.fingers: expected 2 to 5 distinct fingers of {hand.name} "
                                 f"({', '.join(hand.fingers)}), thumb first, found {v!r}")
        elif k in ("scaling", "wrist_weight"):
            _num(src, f"dexpilot.{k}", v, allow_auto=True)
        elif k in ("step_weight", "max_iter"):
            _smooth_field(src, f"dexpilot.{k}", k, v)
        elif k in ("huber_delta", "project_dist", "escape_dist", "eta1", "eta2", "pinch_weight", "pair_weight"):
            _num(src, f"dexpilot.{k}", v)
        else:
            raise InputError(f"{src}: field dexpilot.{k}: expected one of fingers, {', '.join(DEXPILOT_DEFAULTS)}, found {k!r}")
    if not partial:
        if dp.get("escape_dist", 1) < dp.get("project_dist", 0):
            raise InputError(f"{src}: field dexpilot.escape_dist: expected >= project_dist ({dp['project_dist']}), "
                             f"found {dp['escape_dist']}")
    return out


def vector_tasks(cfg: Mapping, hand: HandModel) -> tuple[list[VectorTask], list[tuple[str, str]], list[float]]:
    """The vector objective's robot tasks, the human point pairs they follow and their weights."""
    tasks, human, w = [], [], []
    for e in cfg["vector"]["vectors"]:
        tasks.append(VectorTask(robot_point(e["origin"], hand), robot_point(e["task"], hand)))
        human.append((e["human"][0], e["human"][1]))
        w.append(float(e.get("weight", 1.0)))
    return tasks, human, w


def with_config_tips(hand: HandModel) -> HandModel:
    """A URDF hand whose config (written by ``hands add``) names fingertips other than the proposed ones, reloaded
    with those tips."""
    p = config_path_for(hand)
    src = str(hand.meta.get("file") or "")
    if not src.lower().endswith((".urdf", ".xml")) or p is None or not p.exists():
        return hand
    tips = _read(p).get("tips")
    if isinstance(tips, Mapping) and tips and dict(tips) != hand.meta.get("tips"):
        from .handmodel import load_hand

        return load_hand(src, tips=dict(tips))
    return hand
