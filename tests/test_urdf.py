"""URDF hands (../shared/data/dex-urdf): load through yourdfpy, mimic joints as couplings, FK/IK round trip."""
from __future__ import annotations

import json

import numpy as np
import pytest

from handpipe.stages.handmodel import HandModelError, load_hand
from handpipe.stages.retarget import solve_ik
from handpipe.stages.urdf_hand import load_with_tips, parse_tips, tips_over_proposal


def test_every_dex_urdf_loads_and_round_trips(shared_data, dex_urdf):  # dex_urdf: one per URDF (conftest)
    path = dex_urdf
    h = load_hand(path)
    assert h.check() == []
    assert len(h.fingers) >= 3 and h.meta["proposal"].startswith("proposed fingertips")
    q = h.random_q(300, 4)
    tips = h.fingertips(q)
    r = solve_ik(h, tips, h.fingers)
    assert np.median(r.residual) < 1e-4, np.median(r.residual)
    assert np.percentile(r.residual, 99) < 1e-3, np.percentile(r.residual, 99)
    assert np.all(r.q >= h.lower - 1e-12) and np.all(r.q <= h.upper + 1e-12)
    # fingers with at most 3 joints of their own that move the tip, none shared, are non-redundant: their joints
    # come back (a joint at the tip link's own origin, e.g. Barrett's distal joint without a tip link, cannot move it)
    shared = np.bincount(np.concatenate([h.chain(f).vars for f in h.fingers]), minlength=h.n_joints)
    moves = np.abs(h.jacobians(q[:20])).max(axis=(0, 2)) > 1e-9  # (fingers, joints)
    for i, f in enumerate(h.fingers):
        v = np.array([j for j in h.chain(f).vars if moves[i, j]], dtype=int)
        if 0 < len(v) <= 3 and np.all(shared[v] == 1):
            assert np.median(np.abs(r.q[:, v] - q[:, v])) < 1e-4, f


def test_fk_matches_yourdfpy(shared_data):
    import yourdfpy

    p = shared_data / "dex-urdf" / "schunk_hand" / "schunk_svh_hand_right.urdf"  # has mimic joints
    h = load_hand(p)
    u = yourdfpy.URDF.load(str(p), load_meshes=False, load_collision_meshes=False)
    q = h.random_q(5, 2)
    mine = h.fingertips(q)
    base = h.meta["base_link"]
    for k in range(5):
        u.update_cfg({n: q[k, i] for i, n in enumerate(h.joint_names)})
        Tb = u.get_transform(base, u.base_link)
        for fi, f in enumerate(h.fingers):
            T = np.linalg.inv(Tb) @ u.get_transform(h.meta["tips"][f], u.base_link)
            np.testing.assert_allclose(mine[k, fi], T[:3, 3], atol=1e-9)


def test_mimic_joints_become_couplings(shared_data):
    h = load_hand(shared_data / "dex-urdf" / "inspire_hand" / "inspire_hand_right.urdf")
    assert h.n_joints == 6  # 12 revolute joints, 6 of them mimic
    ch = h.chain("index")
    assert len(ch.joint_names) == 2 and len(ch.vars) == 1
    assert ch.C[1, ch.vars[0]] != 0 and ch.C[1, ch.vars[0]] != 1.0  # multiplier from the URDF


def test_allegro_proposal_and_explicit_tips(shared_data):
    p = shared_data / "dex-urdf" / "allegro_hand" / "allegro_hand_right.urdf"
    h = load_hand(p)
    assert h.meta["tips"] == {"thumb": "link_15.0_tip", "index": "link_3.0_tip", "middle": "link_7.0_tip", "ring": "link_11.0_tip"}
    h2 = load_hand(p, tips=parse_tips("thumb=link_15.0_tip,index=link_3.0_tip"))
    assert h2.fingers == ("thumb", "index") and h2.n_joints == 8
    with pytest.raises(HandModelError, match="link_99"):
        load_hand(p, tips={"index": "link_99"})


def test_left_allegro_index_is_the_finger_next_to_the_thumb(shared_data):
    # the dex-urdf left Allegro keeps the right hand's chain numbers but mirrors the thumb: joints 8-11 are the
    # chain next to it (QA: index and ring were swapped; with them swapped back the open-hand match improved)
    p = shared_data / "dex-urdf" / "allegro_hand" / "allegro_hand_left.urdf"
    h = load_hand(p)
    assert h.meta["tips"] == {"thumb": "link_15.0_tip", "index": "link_11.0_tip", "middle": "link_7.0_tip", "ring": "link_3.0_tip"}
    assert "link_11.0_tip is the finger next to the thumb" in h.meta["proposal"]
    b = h.finger_bases()
    assert np.linalg.norm(b["index"] - b["thumb"]) < np.linalg.norm(b["ring"] - b["thumb"])


def test_barrett_named_by_geometry_and_shadow_wrist_locked(shared_data):
    b = load_hand(shared_data / "dex-urdf" / "barrett_hand" / "bhand_model.urdf")
    assert b.meta["tips"]["thumb"] == "finger_3_dist_link"
    s = load_hand(shared_data / "dex-urdf" / "shadow_hand" / "shadow_hand_right.urdf")
    assert s.meta["base_link"] == "palm" and not any("WRJ" in n.upper() for n in s.joint_names)


def test_parse_tips_errors():
    assert parse_tips("thumb=a, index=b") == {"thumb": "a", "index": "b"}
    with pytest.raises(HandModelError, match="pinky"):
        parse_tips("pinky=a")
    with pytest.raises(HandModelError, match="FINGER=LINK"):
        parse_tips("thumb")
    # a finger named twice used to be accepted, the last one winning
    with pytest.raises(HandModelError, match=r"expected each finger once, found index twice \(index=link_3.0_tip, index=link_7.0_tip\)"):
        parse_tips("index=link_3.0_tip,index=link_7.0_tip")
    with pytest.raises(HandModelError, match=r"expected a link name after index="):
        parse_tips("thumb=a,index=")


def test_partial_tips_keep_the_proposal_for_the_other_fingers(tmp_path, toy_urdf):
    # one finger named used to fail: the palm (the deepest link all fingertip paths share) was then the tip link itself,
    # "finger thumb (thumb_tip) has no movable joint below 'thumb_tip'"
    p = toy_urdf(tmp_path / "toy.urdf")
    proposed = load_hand(p).meta["tips"]
    assert proposed == {"thumb": "thumb_tip", "index": "index_tip", "middle": "middle_tip"}
    h = load_with_tips(p, "thumb=thumb_tip")
    assert h.meta["tips"] == proposed and h.meta["base_link"] == "palm" and h.n_joints == 6
    h = load_with_tips(p, "index=index_dist")           # another link for one finger, the others as proposed
    assert h.meta["tips"] == {**proposed, "index": "index_dist"} and h.fingers == ("thumb", "index", "middle")
    h = load_with_tips(p, "middle=none")                 # FINGER=none leaves a finger out
    assert h.fingers == ("thumb", "index") and h.n_joints == 4
    assert tips_over_proposal(p, {"index": "middle_tip", "middle": "index_tip"}) == {
        "thumb": "thumb_tip", "index": "middle_tip", "middle": "index_tip"}   # a swap names both
    # one link for two fingers: an error naming both (given and given, given and proposed)
    with pytest.raises(HandModelError, match=r"found 'index_tip' for both thumb and index"):
        load_with_tips(p, "thumb=index_tip,index=index_tip")
    with pytest.raises(HandModelError, match=r"found 'middle_tip' for index \(given\) and middle \(proposed\); name middle's tip "
                                             r"too .* or leave middle out \(middle=none\)"):
        load_with_tips(p, "index=middle_tip")
    with pytest.raises(HandModelError, match=r"found 'thumb_tip' for both thumb and index"):   # the API's exact tips too
        load_hand(p, tips={"thumb": "thumb_tip", "index": "thumb_tip"})
    with pytest.raises(HandModelError, match=r"expected fingertips of two or more fingers .* found only thumb \(thumb_tip\)"):
        load_with_tips(p, "index=none,middle=none")
    with pytest.raises(HandModelError, match=r"tips=index=palm: expected a fingertip link below movable joints of index's own"):
        load_hand(p, tips={"thumb": "thumb_tip", "index": "palm"})


def test_partial_tips_on_the_leap_hand(run_cli, shared_data):
    p = shared_data / "dex-urdf" / "leap_hand" / "leap_hand_right.urdf"
    for spec in ("thumb=thumb_tip_head", "index=index_tip_head"):
        code, out, err = run_cli("hands", "show", str(p), "--tips", spec, "--json")
        assert code == 0, err
        assert sorted(json.loads(out)["fingers"]) == ["index", "middle", "ring", "thumb"], spec
    code, out, err = run_cli("hands", "show", str(p), "--tips", "thumb=index_tip_head")
    msg = " ".join(err.split())
    assert code != 0 and "--tips=thumb=index_tip_head: expected a different fingertip link per finger, found 'index_tip_head' for " \
                         "thumb (given) and index (proposed)" in msg, err


def test_bad_urdf_file(tmp_path):
    p = tmp_path / "bad.urdf"
    p.write_text("<robot name='x'><link name='a'/><joint name='j' type='revolute'>")
    with pytest.raises(HandModelError, match="bad.urdf"):
        load_hand(p)
