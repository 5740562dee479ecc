"""URDF robot hands → HandModel, through yourdfpy (a maintained parser; we do not write one).

* Each human finger the robot stands for is a path from the palm to a fingertip link
  (``tips={"thumb": "link_15.0_tip", ...}``).  Without ``tips``, leaf links below at
  least two movable joints are proposed and named from their link names
  (thumb/th, index/ff, middle/mf, ring/rf, little/pinky/lf); leaves whose names say
  nothing (Allegro ``link_3.0_tip``, Barrett ``finger_1_dist_link``) are named by
  geometry: the thumb is the finger whose base lies farthest from the others, the
  rest go index → little starting next to the thumb.  Allegro's numbers
  (0-3 index, 8-11 ring) name places, not fingers: of the two, the one whose base
  is nearer the thumb's is the index (a left Allegro: ``link_11.0_tip``).
  ``proposal`` on the model says what was chosen.
* The hand frame is the deepest link common to every fingertip path (the palm):
  joints above it (a Shadow hand's wrist) are held at zero (clipped into their
  limits) and are not model joints.
* Mimic joints are couplings: chain joint = multiplier · master + offset.
* Revolute and continuous (limits ±π) joints, prismatic joints; joint limits are read.
* The compiled model is kept in a cache file (``model_cache_dir()``), keyed by the URDF's bytes, the ``tips`` and
  ``base_link`` arguments and the code that builds it, so a command loads a URDF hand it has seen before without
  importing yourdfpy (and trimesh, which it imports: ~0.5 s of a command's start-up).
"""
from __future__ import annotations

import hashlib
import json
import os
import re
from collections import defaultdict
from pathlib import Path
from typing import Mapping

import numpy as np

from .handmodel import HUMAN_FINGERS, Chain, HandModel, HandModelError, Step, _compile, axis_to_z

_NAME_RULES = (
    ("thumb", re.compile(r"thumb|(^|[_\W])th(tip|[_\W\d]|$)|^th", re.I)),
    ("index", re.compile(r"index|(^|[_\W])ff(tip|[_\W\d]|$)|^ff|first", re.I)),
    ("middle", re.compile(r"middle|(^|[_\W])mf(tip|[_\W\d]|$)|^mf", re.I)),
    ("ring", re.compile(r"ring|(^|[_\W])rf(tip|[_\W\d]|$)|^rf", re.I)),
    ("little", re.compile(r"little|pinky|(^|[_\W])lf(tip|[_\W\d]|$)|^lf", re.I)),
)


def check_urdf_xml(p: Path) -> None:
    """Strict XML (no recover mode, no entities) and a joint tree: refuse truncation, loops, two parents, dangling links.

    yourdfpy parses leniently (a truncated file loses joints silently) and a joint loop makes every walk up
    the tree endless, so the structure is checked here first, naming the line.
    """
    from lxml import etree

    try:
        parser = etree.XMLParser(recover=False, resolve_entities=False, no_network=True, huge_tree=False)
        root = etree.parse(str(p), parser).getroot()
    except etree.XMLSyntaxError as e:
        line = e.position[0] if getattr(e, "position", None) else e.lineno
        raise HandModelError(f"{p}:{line}: expected well-formed URDF XML, found {e.msg or 'a syntax error'} "
                             f"(a truncated or damaged file?)") from None
    except OSError as e:
        raise HandModelError(f"{p}: expected a readable URDF file, found {type(e).__name__}: {e}") from None
    def local(el) -> str:
        return etree.QName(el).localname if isinstance(el.tag, str) else ""

    if local(root) != "robot":
        raise HandModelError(f"{p}:{root.sourceline}: expected a <robot> root element, found <{local(root) or root.tag}>")
    links = {}
    for el in (c for c in root if local(c) == "link"):
        name = el.get("name")
        if not name:
            raise HandModelError(f"{p}:{el.sourceline}: expected a name on <link>, found none")
        if name in links:
            raise HandModelError(f"{p}:{el.sourceline}: expected unique link names, found link {name!r} twice")
        links[name] = el.sourceline
    parent_of: dict[str, tuple[str, str, int]] = {}
    for el in (c for c in root if local(c) == "joint"):
        jname = el.get("name") or "?"
        pe = next((c for c in el if local(c) == "parent"), None)
        ce = next((c for c in el if local(c) == "child"), None)
        if pe is None or ce is None or not pe.get("link") or not ce.get("link"):
            raise HandModelError(f"{p}:{el.sourceline}: joint {jname!r}: expected <parent link=...> and <child link=...>, found "
                                 f"{'no parent' if pe is None or not pe.get('link') else 'no child'}")
        parent, child = pe.get("link"), ce.get("link")
        for role, ln in (("parent", parent), ("child", child)):
            if ln not in links:
                raise HandModelError(f"{p}:{el.sourceline}: joint {jname!r}: expected its {role} link {ln!r} to be a <link> of the file, found none")
        if child in parent_of:
            other = parent_of[child]
            raise HandModelError(f"{p}:{el.sourceline}: joint {jname!r}: expected link {child!r} to have one parent joint, "
                                 f"found a second one (joint {other[1]!r}, line {other[2]}): a kinematic loop or duplicate")
        parent_of[child] = (parent, jname, el.sourceline)
    for start in parent_of:
        seen = []
        link = start
        while link in parent_of:
            if link in seen:
                loop = seen[seen.index(link):]
                j = parent_of[loop[0]]
                raise HandModelError(f"{p}:{j[2]}: expected a tree of joints, found a loop through links {' -> '.join(loop)} "
                                     f"(joint {j[1]!r})")
            seen.append(link)
            link = parent_of[link][0]


def _load(path: str):
    import yourdfpy

    p = Path(path)
    if not p.exists():
        raise HandModelError(f"{p}: URDF file not found")
    check_urdf_xml(p)
    try:
        return yourdfpy.URDF.load(str(p), build_scene_graph=False, load_meshes=False,
                                  build_collision_scene_graph=False, load_collision_meshes=False)
    except Exception as e:  # yourdfpy raises lxml / assertion errors of its own
        raise HandModelError(f"{p}: expected a valid URDF, found a parse error: {e}") from e


NO_TIP = "none"   # --tips FINGER=none: leave a proposed finger out


def parse_tips(spec: str | None) -> dict[str, str] | None:
    """``thumb=LINK,index=LINK`` → dict; fingers must be human finger names, each named once, with a link
    (or ``none``, which leaves a proposed finger out: ``tips_over_proposal``)."""
    if not spec:
        return None
    out: dict[str, str] = {}
    for part in spec.split(","):
        if "=" not in part:
            raise HandModelError(f"tips={spec}: expected FINGER=LINK pairs separated by commas, found {part!r}", param="tips")
        f, link = (s.strip() for s in part.split("=", 1))
        if f not in HUMAN_FINGERS:
            raise HandModelError(f"tips={spec}: expected a finger name ({', '.join(HUMAN_FINGERS)}), found {f!r}", param="tips")
        if not link:
            raise HandModelError(f"tips={spec}: expected a link name after {f}= (or {f}={NO_TIP} to leave {f} out), found none",
                                 param="tips")
        if f in out:
            raise HandModelError(f"tips={spec}: expected each finger once, found {f} twice ({f}={out[f]}, {f}={link}); "
                                 f"keep the one you mean", param="tips")
        out[f] = link
    return out


def _same_link(tips: Mapping[str, str]) -> tuple[str, str, str] | None:
    """Two fingers with one fingertip link: (first finger, second finger, link), else None."""
    seen: dict[str, str] = {}
    for f, link in tips.items():
        if link in seen:
            return seen[link], f, link
        seen[link] = f
    return None


def tips_over_proposal(path: str | Path, given: Mapping[str, str] | None) -> dict[str, str] | None:
    """The fingertips of the URDF hand at ``path`` with ``given`` (``--tips``, partial): the given fingers use the
    given links, ``FINGER=none`` leaves a finger out, the other fingers keep the proposed links.  One link for two
    fingers is an error naming both.  ``None`` when nothing is given (the proposal)."""
    if not given:
        return None
    spec = ",".join(f"{f}={link}" for f, link in given.items())
    try:
        proposed = dict(load_urdf_hand(path).meta["tips"])
    except HandModelError:  # nothing to propose (no leaf link below two joints): the given fingers are the hand
        proposed = {}
    tips = {f: link for f, link in proposed.items() if given.get(f) != NO_TIP}
    tips.update({f: link for f, link in given.items() if link != NO_TIP})
    clash = _same_link(tips)
    if clash:
        a, b, link = clash
        if a in given and b in given:
            raise HandModelError(f"tips={spec}: expected a different fingertip link per finger, found {link!r} for both {a} and {b}",
                                 param="tips")
        mine, theirs = (a, b) if a in given else (b, a)
        raise HandModelError(f"tips={spec}: expected a different fingertip link per finger, found {link!r} for {mine} (given) "
                             f"and {theirs} (proposed); name {theirs}'s tip too ({mine}={link},{theirs}=LINK) or leave "
                             f"{theirs} out ({theirs}={NO_TIP})", param="tips")
    order = [f for f in HUMAN_FINGERS if f in tips]
    return {f: tips[f] for f in order}


def load_with_tips(name_or_path: str | Path, spec: str | None) -> HandModel:
    """A hand as the ``--tips`` flag asks: a URDF hand with ``tips_over_proposal`` of the parsed ``spec``; any other
    hand (or no ``spec``) as ``load_hand`` gives it."""
    from .handmodel_files import load_hand

    given = parse_tips(spec)
    if given and str(name_or_path).lower().endswith((".urdf", ".xml")):
        return load_hand(name_or_path, tips=tips_over_proposal(name_or_path, given))
    return load_hand(name_or_path)


CACHE_FORMAT = 1  # the cache file's layout (``_to_json``); the code that fills it is part of the key anyway
# entries kept in ``urdf/`` (a few kB each; every handpipe upgrade and every edited URDF is a new key): writing a new
# one removes the least recently used beyond this (a hit refreshes an entry's time)
CACHE_MAX_ENTRIES = 256


def model_cache_dir() -> Path:
    """Where compiled URDF hands are cached: ``$HANDPIPE_CACHE_DIR``, else ``$XDG_CACHE_HOME/handpipe``, else
    ``~/.cache/handpipe``."""
    d = os.environ.get("HANDPIPE_CACHE_DIR")
    if d:
        return Path(d)
    x = os.environ.get("XDG_CACHE_HOME")
    return (Path(x) if x else Path.home() / ".cache") / "handpipe"


def _cache_key(data: bytes, tips: Mapping[str, str] | None, base_link: str | None) -> str:
    """sha256 of everything the compiled model depends on: the URDF's bytes, the arguments, the cache format and the
    source of the code that builds it (this module, ``handmodel`` and yourdfpy's parser, found without importing it)."""
    from importlib.util import find_spec

    from . import handmodel

    h = hashlib.sha256()
    h.update(json.dumps([CACHE_FORMAT, None if tips is None else list(tips.items()), base_link]).encode())
    spec = find_spec("yourdfpy")
    parser = [Path(spec.origin).with_name("urdf.py")] if spec is not None and spec.origin else []
    for f in [Path(__file__), Path(handmodel.__file__), *parser]:
        try:
            h.update(f.read_bytes())
        except OSError:
            h.update(b"?")
    h.update(data)
    return h.hexdigest()


def _to_json(hand: HandModel) -> dict:
    """The path-independent part of a compiled URDF hand, exactly (floats as JSON reprs round-trip bit for bit)."""
    def step(s: Step) -> dict:
        return {"kind": s.kind, "M": None if s.M is None else s.M.ravel().tolist(), "joint": s.joint,
                "scalable": s.scalable}
    return {"format": CACHE_FORMAT, "joint_names": list(hand.joint_names), "lower": hand.lower.tolist(),
            "upper": hand.upper.tolist(), "joint_types": list(hand.joint_types),
            "base_link": hand.meta["base_link"], "tips": hand.meta["tips"], "proposal": hand.meta["proposal"],
            "chains": [{"finger": c.finger, "steps": [step(s) for s in c.steps], "joint_names": list(c.joint_names),
                        "C": c.C.tolist(), "n_indep": int(c.C.shape[1]), "c0": c.c0.tolist(), "tip_link": c.tip_link}
                       for c in hand.chains]}


def _from_json(d: dict, src: str, name: str | None) -> HandModel:
    if d.get("format") != CACHE_FORMAT:
        raise ValueError(f"cache format {d.get('format')!r}")
    chains = []
    for c in d["chains"]:
        steps = tuple(Step(s["kind"], None if s["M"] is None else np.array(s["M"], float).reshape(4, 4),
                           int(s["joint"]), bool(s["scalable"])) for s in c["steps"])
        C = np.array(c["C"], float).reshape(len(c["joint_names"]), int(c["n_indep"]))
        chains.append(Chain(c["finger"], steps, tuple(c["joint_names"]), C, np.array(c["c0"], float), c["tip_link"]))
    return _model(src, name, tuple(d["joint_names"]), np.array(d["lower"], float), np.array(d["upper"], float),
                  tuple(chains), tuple(d["joint_types"]), d["base_link"], dict(d["tips"]), d["proposal"])


def _model(src, name, joint_names, lower, upper, chains, types, base_link, tips, proposal) -> HandModel:
    return HandModel(name=name or Path(src).stem, joint_names=joint_names, lower=lower, upper=upper, chains=chains,
                     joint_types=types, description=f"URDF hand {Path(src).name}", source=src,
                     meta={"file": src, "base_link": base_link, "tips": dict(tips), "proposal": proposal})


def load_urdf_hand(path: str | Path, tips: Mapping[str, str] | None = None, base_link: str | None = None,
                   name: str | None = None, cache: bool = True) -> HandModel:
    """The URDF hand at ``path`` (see the module docstring).  With ``cache`` a model compiled before from the same
    bytes, arguments and code is read from ``model_cache_dir()`` instead of parsing the file again: the strict XML
    check is then covered too, since an entry is written only after these very bytes passed it and compiled.  A
    damaged or unreadable entry is ignored (and rewritten); a cache directory that cannot be written is skipped."""
    p = Path(path)
    src = str(path)
    if not cache:
        return _build(src, tips, base_link, name)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise HandModelError(f"{p}: URDF file not found") from None
    except OSError as e:
        raise HandModelError(f"{p}: expected a readable URDF file, found {type(e).__name__}: {e}") from None
    entry = model_cache_dir() / "urdf" / f"{_cache_key(data, tips, base_link)}.json"
    try:
        hand = _from_json(json.loads(entry.read_text()), src, name)
    except (OSError, ValueError, KeyError, TypeError, IndexError, AttributeError):  # no entry yet, or a damaged one
        pass
    else:
        try:
            os.utime(entry)   # recently used: kept by the pruning below
        except OSError:
            pass
        return hand
    hand = _build(src, tips, base_link, name)
    try:
        from handpipe.schemas.files import staged_path

        with staged_path(entry) as tmp:
            tmp.write_text(json.dumps(_to_json(hand)))
        _prune_cache(entry.parent, CACHE_MAX_ENTRIES)
    except OSError:  # a read-only or full cache directory costs the next run the parse, nothing else
        pass
    return hand


def _prune_cache(d: Path, keep: int) -> None:
    """Remove the least recently used entries of cache directory ``d`` beyond ``keep`` (another process may remove
    the same ones at the same time: a vanished file is no error)."""
    entries = []
    for f in d.glob("*.json"):
        try:
            entries.append((f.stat().st_mtime_ns, f.name, f))
        except OSError:
            continue
    for _, _, f in sorted(entries, reverse=True)[keep:]:
        try:
            f.unlink()
        except OSError:
            pass


def _build(path: str, tips: Mapping[str, str] | None, base_link: str | None, name: str | None) -> HandModel:
    u = _load(str(path))
    robot = u.robot
    src = str(path)
    by_child = {j.child: j for j in robot.joints}
    children = defaultdict(list)
    for j in robot.joints:
        children[j.parent].append(j)
    links = [l.name for l in robot.links]
    for j in robot.joints:
        if j.type not in ("revolute", "continuous", "prismatic", "fixed"):
            raise HandModelError(f"{src}: joint {j.name!r}: expected a revolute, continuous, prismatic or fixed joint, found {j.type!r}")

    def path_to(link: str) -> list:
        out = []
        while link in by_child:
            j = by_child[link]
            out.append(j)
            link = j.parent
        return out[::-1]

    def movable(js) -> list:
        return [j for j in js if j.type != "fixed"]

    proposal = ""
    if tips is None:
        leaves = [l for l in links if not children[l] and len(movable(path_to(l))) >= 2]
        if not leaves:
            raise HandModelError(f"{src}: found no leaf link below two or more movable joints; name the fingertips with tips=thumb=LINK,index=LINK,...",
                                 param="tips")
        tips, proposal = _propose(leaves, path_to, src)
    clash = _same_link(tips)
    if clash:
        raise HandModelError(f"{src}: `tips`: expected a different fingertip link per finger, found {clash[2]!r} for both "
                             f"{clash[0]} and {clash[1]}", param="tips")
    for f, link in tips.items():
        if link not in links:
            close = [l for l in links if "tip" in l.lower()][:8]
            raise HandModelError(f"{src}: tips={f}={link}: expected a link of the URDF, found no link {link!r}"
                                 + (f" (links with 'tip': {', '.join(close)})" if close else ""), param="tips")
    fingers = [f for f in HUMAN_FINGERS if f in tips] + [f for f in tips if f not in HUMAN_FINGERS]
    paths = {f: path_to(tips[f]) for f in fingers}

    # palm = deepest common link of all fingertip paths (root if only the root is shared)
    def link_chain(f):
        ps = paths[f]
        return ([ps[0].parent] if ps else [tips[f]]) + [j.child for j in ps]
    chains_links = [link_chain(f) for f in fingers]
    if base_link is None and len(fingers) == 1:
        f = fingers[0]
        raise HandModelError(f"{src}: `tips`: expected fingertips of two or more fingers (the palm is the deepest link their "
                             f"paths share), found only {f} ({tips[f]}); name another finger's tip too", param="tips")
    if base_link is None:
        common = chains_links[0]
        for cl in chains_links[1:]:
            k = 0
            while k < min(len(common), len(cl)) and common[k] == cl[k]:
                k += 1
            common = common[:k]
        if not common:
            raise HandModelError(f"{src}: the fingertip links share no common ancestor link")
        base_link = common[-1]
    elif base_link not in links:
        raise HandModelError(f"{src}: base link {base_link!r} not found in the URDF")

    # independent joints: movable, non-mimic joints below the palm on any finger path (URDF order)
    jmap = {j.name: j for j in robot.joints}
    below = {}
    for f in fingers:
        cl = link_chain(f)
        if base_link not in cl:
            raise HandModelError(f"{src}: fingertip {tips[f]!r} of {f} is not below base link {base_link!r}")
        start = cl.index(base_link)
        below[f] = paths[f][start:]
    used = {j.name for f in fingers for j in below[f] if j.type != "fixed"}

    def master(j):
        seen = set()
        mult, off = 1.0, 0.0
        while j.mimic is not None:
            if j.name in seen:
                raise HandModelError(f"{src}: mimic joints form a cycle at {j.name!r}")
            seen.add(j.name)
            m = jmap.get(j.mimic.joint)
            if m is None:
                raise HandModelError(f"{src}: joint {j.name!r} mimics unknown joint {j.mimic.joint!r}")
            mm = 1.0 if j.mimic.multiplier is None else float(j.mimic.multiplier)
            oo = 0.0 if j.mimic.offset is None else float(j.mimic.offset)
            # q_j = mult·q_cur + off and q_cur = mm·q_m + oo  ⇒  q_j = (mult·mm)·q_m + (mult·oo + off)
            mult, off = mult * mm, mult * oo + off
            j = m
        return j, mult, off

    indep = []
    for j in robot.joints:
        if j.name in used:
            m, _, _ = master(j)
            if m.name not in indep:
                indep.append(m.name)
    order = [j.name for j in robot.joints]
    indep.sort(key=order.index)
    lower, upper, types = [], [], []
    for n in indep:
        j = jmap[n]
        if j.type == "continuous" or j.limit is None or j.limit.lower is None or j.limit.upper is None:
            lo, hi = (-np.pi, np.pi) if j.type != "prismatic" else (-0.1, 0.1)
        else:
            lo, hi = float(j.limit.lower), float(j.limit.upper)
        if lo > hi:
            raise HandModelError(f"{src}: joint {n!r}: limit lower {lo} > upper {hi}")
        lower.append(lo)
        upper.append(hi)
        types.append("prismatic" if j.type == "prismatic" else "revolute")

    chains = []
    for f in fingers:
        steps: list[Step] = []
        cj, rows, offs = [], [], []
        seen_joint = False
        for j in below[f]:
            M = np.asarray(j.origin if j.origin is not None else np.eye(4), float)
            if j.type == "fixed":
                steps.append(Step("M", M, scalable=seen_joint))
                steps.append(Step("F"))
                continue
            A = axis_to_z(np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), float))
            A4 = np.eye(4)
            A4[:3, :3] = A
            steps.append(Step("M", M @ A4, scalable=seen_joint))
            m, mult, off = master(j)
            row = np.zeros(len(indep))
            row[indep.index(m.name)] = mult
            k = len(cj)
            cj.append(j.name)
            rows.append(row)
            offs.append(off)
            steps.append(Step("P" if j.type == "prismatic" else "R", joint=k))
            back = np.eye(4)
            back[:3, :3] = A.T
            steps.append(Step("M", back, scalable=True))
            steps.append(Step("F"))
            seen_joint = True
        if steps and steps[-1].kind == "F":
            steps = steps[:-1]
        if not cj:
            raise HandModelError(f"{src}: tips={f}={tips[f]}: expected a fingertip link below movable joints of {f}'s own, found "
                                 f"no movable joint between the palm {base_link!r} (the deepest link every fingertip path "
                                 f"shares) and {tips[f]!r}; name a link further out", param="tips")
        # the base (palm → first joint) must not scale: put a non-scalable identity first so
        # _base_origin stops at the first joint's origin
        steps = [Step("M", np.eye(4), scalable=False)] + steps
        chains.append(Chain(f, _compile(_split_first(steps)), tuple(cj), np.array(rows), np.array(offs), tip_link=tips[f]))

    return _model(src, name, tuple(indep), np.array(lower), np.array(upper), tuple(chains), tuple(types), base_link,
                  tips, proposal)


def _split_first(steps: list[Step]) -> list[Step]:
    """Mark everything up to the first joint's origin as the (unscaled) base: the first joint origin
    transform M·A is split so the translation part stays in the base."""
    out = []
    seen = False
    for s in steps:
        if s.kind in ("R", "P"):
            seen = True
        if s.kind == "M" and not seen:
            out.append(Step("M", s.M, scalable=False))
        else:
            out.append(s)
    return out


# Allegro names links by joint index: 0-3 index, 4-7 middle, 8-11 ring, 12-15 thumb (Wonik convention, right hand;
# a left hand swaps index and ring: ``_propose`` checks which is next to the thumb).
_ALLEGRO = re.compile(r"^link_(3|7|11|15)\.0_tip$")
_ALLEGRO_FINGER = {"3": "index", "7": "middle", "11": "ring", "15": "thumb"}


def _propose(leaves: list[str], path_to, src: str) -> tuple[dict[str, str], str]:
    named: dict[str, str] = {}
    unnamed = []
    notes = []
    by_number = set()   # fingers named by Allegro's joint numbers, which say nothing about the side of the hand

    def base_pos(leaf):
        """The finger's base (first movable joint origin) in the root frame at zero."""
        T = np.eye(4)
        for j in path_to(leaf):
            T = T @ np.asarray(j.origin if j.origin is not None else np.eye(4))
            if j.type != "fixed":
                return T[:3, 3]
        return T[:3, 3]
    for leaf in leaves:
        m = _ALLEGRO.match(leaf)
        hits = [_ALLEGRO_FINGER[m.group(1)]] if m else [f for f, rx in _NAME_RULES if rx.search(leaf)]
        if len(hits) == 1:
            if hits[0] in named:
                notes.append(f"{leaf} also looks like the {hits[0]}, kept {named[hits[0]]}")
                continue
            named[hits[0]] = leaf
            if m:
                by_number.add(hits[0])
        else:
            unnamed.append(leaf)
    if {"thumb", "index", "ring"} <= by_number:
        # Allegro numbers its chains by place, not by finger: the dex-urdf left hand mirrors only the thumb, so
        # joints 0-3 (the right hand's index) are there the finger farthest from the thumb.  The index is the
        # one next to the thumb.
        t = base_pos(named["thumb"])
        if np.linalg.norm(base_pos(named["ring"]) - t) < np.linalg.norm(base_pos(named["index"]) - t):
            named["index"], named["ring"] = named["ring"], named["index"]
            notes.append(f"{named['index']} is the finger next to the thumb (a left hand): index={named['index']}, "
                         f"ring={named['ring']}")
    if unnamed and len(named) < 5:
        # name by geometry
        free = [f for f in HUMAN_FINGERS if f not in named]
        P = np.array([base_pos(l) for l in unnamed])
        order = list(range(len(unnamed)))
        if "thumb" in free and len(unnamed) >= 2:
            # the thumb's base lies off the line through the other finger bases
            def off_line(i):
                R = np.delete(P, i, 0)
                c = R.mean(0)
                if len(R) == 1:
                    return float(np.linalg.norm(P[i] - c))
                u = np.linalg.svd(R - c, full_matrices=False)[2][0]
                res = R - c - np.outer((R - c) @ u, u)
                d = P[i] - c - np.dot(P[i] - c, u) * u
                return float(np.linalg.norm(d) - np.sqrt(np.mean(np.sum(res ** 2, axis=1))))
            ti = int(np.argmax([off_line(i) for i in range(len(unnamed))]))
            rest = [i for i in order if i != ti]
            # order the others along their main spread direction, starting next to the thumb
            Q = P[rest] - P[rest].mean(0)
            axis = np.linalg.svd(Q, full_matrices=False)[2][0] if len(rest) > 1 else np.array([1.0, 0, 0])
            s = Q @ axis
            if np.dot(P[ti] - P[rest].mean(0), axis) > 0:
                s = -s
            rest = [rest[i] for i in np.argsort(s)]
            seq = [ti] + rest
        else:
            seq = order
        for f, i in zip(free, seq):
            named[f] = unnamed[i]
        extra = [unnamed[i] for i in seq[len(free):]]
        if extra:
            notes.append(f"leaf links left unassigned: {', '.join(extra)}")
    tips = {f: named[f] for f in HUMAN_FINGERS if f in named}
    text = "proposed fingertips (leaf links; override with --tips): " + ", ".join(f"{f}={l}" for f, l in tips.items())
    if notes:
        text += "; " + "; ".join(notes)
    return tips, text


def tip_link_problems(hand: HandModel) -> list[str]:
    """Fingers whose tip link is the last joint's own link (Barrett-style URDFs have no fingertip link beyond the
    distal joint): that joint then moves no fingertip and retargeting cannot set it.  One message per finger,
    with the fix."""
    idle = set(hand.idle_joints())
    out = []
    for ch in hand.chains:
        last = ch.joint_names[-1] if ch.joint_names else None
        masters = [hand.joint_names[i] for i in np.flatnonzero(ch.C[-1])] if len(ch.C) else []
        if last is not None and masters and all(m in idle for m in masters):
            out.append(f"{hand.source}: finger {ch.finger}: tip link {ch.tip_link!r} is the link of its last joint "
                       f"{last!r} (the URDF has no fingertip link beyond it), so {last} moves no fingertip; fix: add a "
                       f"fixed joint from {ch.tip_link} to a new link at the fingertip, e.g. <joint name=\"{ch.tip_link}_tip_joint\" "
                       f"type=\"fixed\"><parent link=\"{ch.tip_link}\"/><child link=\"{ch.tip_link}_tip\"/><origin xyz=\"X Y Z\"/>"
                       f"</joint><link name=\"{ch.tip_link}_tip\"/> (X Y Z: the fingertip in the {ch.tip_link} frame, m), then "
                       f"--tips {ch.finger}={ch.tip_link}_tip")
    return out


def require_tip_links(hand: HandModel) -> None:
    """Refuse a URDF hand a finger of which has no fingertip link beyond its last joint (``tip_link_problems``): that
    joint would move no fingertip and retargeting would leave it wherever it starts, without a word.  The one check
    of ``hands add`` and of loading a URDF hand for retargeting (``fit retarget``, ``fit compare-synergies
    --retarget-onto``); other hand models are left alone."""
    if not str(hand.meta.get("file") or hand.source or "").lower().endswith((".urdf", ".xml")):
        return
    bad = tip_link_problems(hand)
    if bad:
        raise HandModelError(bad[0] + (f" (and {len(bad) - 1} more finger(s) alike)" if len(bad) > 1 else ""))
