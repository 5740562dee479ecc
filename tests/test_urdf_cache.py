"""The cache of compiled URDF hands (stages/urdf_hand.py): a cached load is the fresh load, a changed file, other
tips or a damaged entry miss it, and a cached load does not import yourdfpy."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from handpipe.stages.handmodel import HandModelError
from handpipe.stages.urdf_hand import load_urdf_hand, model_cache_dir

# a two-finger hand: a mimic joint (coupling), a fixed tip link, a prismatic joint, a wrist above the palm
URDF = """<?xml version="1.0"?>
<robot name="toy">
  <link name="base"/><link name="palm"/>
  <link name="i1"/><link name="i2"/><link name="index_tip"/>
  <link name="t1"/><link name="t2"/><link name="thumb_tip"/>
  <joint name="wrist" type="revolute"><parent link="base"/><child link="palm"/><axis xyz="0 1 0"/>
    <origin xyz="0 0 0.03"/><limit lower="-0.5" upper="0.5"/></joint>
  <joint name="ij1" type="revolute"><parent link="palm"/><child link="i1"/><origin xyz="0.01 0 0.09" rpy="0 0 0.1"/>
    <axis xyz="0 1 0"/><limit lower="-0.2" upper="1.6"/></joint>
  <joint name="ij2" type="revolute"><parent link="i1"/><child link="i2"/><origin xyz="0 0 0.045"/>
    <axis xyz="0 1 0"/><limit lower="0" upper="1.7"/><mimic joint="ij1" multiplier="0.8" offset="0.05"/></joint>
  <joint name="itip" type="fixed"><parent link="i2"/><child link="index_tip"/><origin xyz="0 0 0.03"/></joint>
  <joint name="tj1" type="revolute"><parent link="palm"/><child link="t1"/><origin xyz="0.03 0.02 0.02" rpy="0.3 0.2 0"/>
    <axis xyz="1 0 0"/><limit lower="-1.0" upper="1.0"/></joint>
  <joint name="tj2" type="prismatic"><parent link="t1"/><child link="t2"/><origin xyz="0 0 0.04"/>
    <axis xyz="0 0 1"/><limit lower="0" upper="0.02"/></joint>
  <joint name="ttip" type="fixed"><parent link="t2"/><child link="thumb_tip"/><origin xyz="0 0.01 0.02"/></joint>
</robot>
"""


def _entries():
    d = model_cache_dir() / "urdf"
    return sorted(d.glob("*.json")) if d.is_dir() else []


def _same_model(a, b, seed=0):
    assert (a.joint_names, a.fingers, a.joint_types, a.meta) == (b.joint_names, b.fingers, b.joint_types, b.meta)
    np.testing.assert_array_equal(a.lower, b.lower)
    np.testing.assert_array_equal(a.upper, b.upper)
    q = a.random_q(50, seed)
    np.testing.assert_array_equal(a.fingertips(q), b.fingertips(q))   # bit for bit: the same compiled chains
    np.testing.assert_array_equal(a.jacobians(q), b.jacobians(q))
    for f in a.fingers:
        np.testing.assert_array_equal(a.link_frames(q)[f], b.link_frames(q)[f])


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HANDPIPE_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_a_cached_load_is_the_fresh_load(tmp_path, cache):
    p = tmp_path / "toy.urdf"
    p.write_text(URDF)
    fresh = load_urdf_hand(p, cache=False)
    assert _entries() == []
    first = load_urdf_hand(p)                       # miss: parsed and written
    assert len(_entries()) == 1 and _entries()[0].parent == cache / "urdf"
    cached = load_urdf_hand(p)                      # hit
    _same_model(fresh, first)
    _same_model(fresh, cached, seed=3)
    assert fresh.meta["base_link"] == "palm" and fresh.n_joints == 3 and len(fresh.chain("index").vars) == 1  # mimic: a coupling
    # the same bytes elsewhere: the entry serves it, under the new path's name
    other = tmp_path / "copy" / "other.urdf"
    other.parent.mkdir()
    other.write_text(URDF)
    h = load_urdf_hand(other)
    assert len(_entries()) == 1 and h.name == "other" and h.source == str(other) and h.meta["file"] == str(other)


def test_a_changed_file_or_other_tips_miss_the_cache(tmp_path, cache):
    p = tmp_path / "toy.urdf"
    p.write_text(URDF)
    a = load_urdf_hand(p)
    p.write_text(URDF.replace('lower="-0.2" upper="1.6"', 'lower="-0.2" upper="1.2"'))
    b = load_urdf_hand(p)
    assert len(_entries()) == 2
    assert a.upper[a.joint_names.index("ij1")] == 1.6 and b.upper[b.joint_names.index("ij1")] == 1.2
    tips = {"thumb": "thumb_tip", "index": "i2"}
    c = load_urdf_hand(p, tips=tips)
    assert len(_entries()) == 3 and c.meta["tips"] == tips and c.chain("index").tip_link == "i2"
    _same_model(c, load_urdf_hand(p, tips=tips, cache=False))


def test_a_damaged_entry_is_ignored_and_rewritten(tmp_path, cache):
    p = tmp_path / "toy.urdf"
    p.write_text(URDF)
    fresh = load_urdf_hand(p, cache=False)
    load_urdf_hand(p)
    (entry,) = _entries()
    good = entry.read_text()
    bad_chain = json.dumps({**json.loads(good), "chains": [{"finger": "index"}]})
    for damage in (good[: len(good) // 2], json.dumps({**json.loads(good), "format": -1}), bad_chain, "[]", ""):
        entry.write_text(damage)
        _same_model(fresh, load_urdf_hand(p))
        assert json.loads(entry.read_text())["format"] == 1 and entry.read_text() != damage


def test_an_unwritable_cache_is_skipped_and_errors_are_not_cached(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    monkeypatch.setenv("HANDPIPE_CACHE_DIR", str(blocker))  # a file, not a directory: nothing can be written
    p = tmp_path / "toy.urdf"
    p.write_text(URDF)
    _same_model(load_urdf_hand(p, cache=False), load_urdf_hand(p))
    monkeypatch.setenv("HANDPIPE_CACHE_DIR", str(tmp_path / "cache"))
    with pytest.raises(HandModelError, match="link_99"):
        load_urdf_hand(p, tips={"index": "link_99"})
    with pytest.raises(HandModelError, match="link_99"):
        load_urdf_hand(p, tips={"index": "link_99"})
    assert _entries() == []
    with pytest.raises(HandModelError, match="not found"):
        load_urdf_hand(tmp_path / "missing.urdf")


def test_the_cache_dir_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.delenv("HANDPIPE_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert model_cache_dir() == tmp_path / "xdg" / "handpipe"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert model_cache_dir() == tmp_path / "home" / ".cache" / "handpipe"
    monkeypatch.setenv("HANDPIPE_CACHE_DIR", str(tmp_path / "mine"))
    assert model_cache_dir() == tmp_path / "mine"


def test_a_cached_load_does_not_import_yourdfpy(tmp_path, cache):
    p = tmp_path / "toy.urdf"
    p.write_text(URDF)
    code = ("import sys; from handpipe.stages.handmodel import load_hand; h = load_hand(sys.argv[1]); "
            "print(h.fingers, 'yourdfpy' in sys.modules, 'trimesh' in sys.modules)")
    runs = [subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, check=True).stdout.split()
            for _ in range(2)]
    assert runs[0][-2:] == ["True", "True"]        # the first load parses (yourdfpy imports trimesh)
    assert runs[1][-2:] == ["False", "False"], runs  # the second reads the cache


def test_the_cache_keeps_the_most_recently_used_entries(tmp_path, cache, monkeypatch):
    # every edited URDF (and every handpipe upgrade) is a new key: writing an entry removes the least recently used
    # beyond CACHE_MAX_ENTRIES, and a hit counts as a use
    import os

    from handpipe.stages import urdf_hand

    monkeypatch.setattr(urdf_hand, "CACHE_MAX_ENTRIES", 2)
    paths = []
    for k in range(3):
        p = tmp_path / f"toy{k}.urdf"
        p.write_text(URDF + f"<!-- variant {k} -->\n")
        paths.append(p)
    load_urdf_hand(paths[0])
    (e0,) = _entries()
    load_urdf_hand(paths[1])
    (e1,) = set(_entries()) - {e0}
    os.utime(e0, ns=(10**18,) * 2)            # toy0 used long ago, toy1 later (whatever the clock's resolution)
    os.utime(e1, ns=(10**18 + 10**9,) * 2)
    load_urdf_hand(paths[0])                  # a hit: toy0's entry becomes the most recently used
    load_urdf_hand(paths[2])                  # a new entry: the least recently used one, toy1's, goes
    kept = set(_entries())
    assert len(kept) == 2 and e0 in kept and e1 not in kept
