"""Hand models as data: published check values, batched FK/Jacobians, scaling, couplings, validation errors."""
from __future__ import annotations

import json

import numpy as np
import pytest

from handpipe.schemas import HUMAN24_JOINTS, resource_dir
from handpipe.stages.handmodel import HandModelError, hand_from_dict, list_hands, load_hand, manipulability

MM = 1e-3


def test_human24_check_values_spec3():
    h = load_hand("human24")
    assert h.name == "human24" and h.joint_names == HUMAN24_JOINTS
    assert h.fingers == ("thumb", "index", "middle", "ring", "little")
    tips = h.fingertips(np.zeros((1, 24)))[0] / MM
    want = [(-42.5, 73.6, 0), (-28.4, 139.1, 0), (0, 152.5, 0), (28.4, 139.1, 0), (49.0, 109.0, 0)]
    np.testing.assert_allclose(tips, want, atol=0.06)
    # limits in radians, published ring/little MCP_aa swapped to [-30, 0] deg
    i = HUMAN24_JOINTS.index("ring_mcp_aa")
    assert np.isclose(h.lower[i], np.deg2rad(-30)) and h.upper[i] == 0
    assert np.isclose(h.upper[HUMAN24_JOINTS.index("little_pip")], np.deg2rad(135))


def test_fk_shapes_batched_and_link_frames():
    h = load_hand("human24")
    q = h.random_q(7, 3)
    tips = h.fingertips(q)
    assert tips.shape == (7, 5, 3)
    frames = h.link_frames(q)
    assert set(frames) == set(h.fingers)
    assert frames["index"].shape == (7, 5 + 1, 4, 4) and frames["thumb"].shape == (7, 4 + 1, 4, 4)
    np.testing.assert_allclose(frames["index"][:, -1, :3, 3], tips[:, 1])
    # batched equals one frame at a time
    for k in range(7):
        np.testing.assert_allclose(h.fingertips(q[k:k + 1])[0], tips[k], atol=1e-15)
    # rotations stay orthonormal
    R = frames["little"][:, :, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)


@pytest.mark.parametrize("name", list_hands())
def test_shipped_models_check_and_jacobian_matches_finite_differences(name):
    h = load_hand(name)
    assert h.check() == []
    q = h.random_q(5, 11, margin=0.02)
    J = h.jacobians(q)
    assert J.shape == (5, len(h.fingers), 3, h.n_joints)
    eps = 1e-7
    for j in range(h.n_joints):
        dq = np.zeros(h.n_joints)
        dq[j] = eps
        num = (h.fingertips(q + dq) - h.fingertips(q - dq)) / (2 * eps)
        np.testing.assert_allclose(J[..., j], num, atol=1e-7)


def test_scaling_sets_finger_lengths_and_scales_tips_about_base():
    h = load_hand("human24")
    want = {"thumb": 0.115, "index": 0.165, "middle": 0.170, "ring": 0.160, "little": 0.140}
    s = h.scaled(want)
    got = s.finger_lengths()
    for f in want:
        assert got[f] == pytest.approx(want[f], rel=1e-12)
    # any configuration: tip - base scales by the factor (rotations are unchanged)
    q = h.random_q(20, 5)
    base = h.finger_bases()
    k = {f: want[f] / h.finger_lengths()[f] for f in want}
    t0, t1 = h.fingertips(q), s.fingertips(q)
    for i, f in enumerate(h.fingers):
        np.testing.assert_allclose(t1[:, i] - base[f], k[f] * (t0[:, i] - base[f]), atol=1e-12)
    # the original is untouched
    assert h.finger_lengths()["index"] == pytest.approx(0.127)


def test_scaling_rejects_bad_lengths():
    h = load_hand("human24")
    with pytest.raises(HandModelError, match="index"):
        h.scaled({"index": -1.0})
    with pytest.raises(HandModelError, match="pinky"):
        h.scaled({"pinky": 0.1})


def test_dexmart_check_values_spec6_and_coupling():
    h = load_hand("dexmart")
    assert h.n_joints == 15 and h.fingers == ("thumb", "index", "middle", "ring", "little")
    tips0 = h.fingertips(np.zeros((1, 15)))[0] / MM
    want0 = [(-18.4, 35.6, 107.4), (187.7, 0.5, 79.3), (200.5, -4.9, 14.0), (194.1, -3.6, -1.8), (173.8, 11.4, -62.4)]
    np.testing.assert_allclose(tips0, want0, atol=0.06)
    # distal = medial: the chain joint values of the coupled distal joints equal the medial variables
    q = h.random_q(10, 2)
    cj = h.chain_joints(q)
    for f in h.fingers:
        np.testing.assert_array_equal(cj[f"{f}_dist"], q[:, h.joint_names.index(f"{f}_med")])


def test_dexmart_mean_posture_check_values():
    h = load_hand("dexmart")
    # Table 3 zero offset c̄ (deg), joint order f_abd f_prox f_med, stored with the model
    want = [(42.9, 91.5, 34.8), (132.6, 64.0, 54.8), (127.0, 79.8, 21.3), (115.0, 82.6, 7.2), (109.1, 82.5, -22.4)]
    q = np.deg2rad(np.array(h.meta["zero_offset_deg"], float))[None]
    np.testing.assert_allclose(h.fingertips(q)[0] / MM, want, atol=0.06)


def test_manipulability_indices():
    J = np.diag([2.0, 1.0, 0.5])[None]
    s1, s2 = manipulability(J)
    assert s1[0] == pytest.approx(0.25) and s2[0] == pytest.approx(np.sqrt(np.linalg.det(J[0] @ J[0].T)))
    Jr = np.random.default_rng(0).normal(size=(4, 3, 5))
    s1, s2 = manipulability(Jr)
    sv = np.linalg.svd(Jr, compute_uv=False)
    np.testing.assert_allclose(s1, sv[:, 2] / sv[:, 0])
    np.testing.assert_allclose(s2, np.sqrt(np.linalg.det(Jr @ np.swapaxes(Jr, 1, 2))))
    z1, z2 = manipulability(np.ones((2, 3, 1)))
    assert np.all(z1 == 0) and np.all(z2 == 0)


def test_manipulability_closed_form_matches_svd():
    """The closed form (3 x n, n <= 6) against the singular values, also for near-singular and rank-2 Jacobians
    (where det(JJᵀ) computed from JJᵀ itself would lose the smallest singular value)."""
    rng = np.random.default_rng(3)
    for n in (3, 4, 5, 6, 7):     # 7: the SVD path
        J = rng.normal(size=(200, 3, n)) * 0.05
        sv = np.linalg.svd(J, compute_uv=False)
        s1, s2 = manipulability(J)
        np.testing.assert_allclose(s1, sv[:, 2] / sv[:, 0], rtol=1e-9)
        np.testing.assert_allclose(s2, np.prod(sv, axis=1), rtol=1e-9)
    for smin in (1e-4, 1e-8, 0.0):
        U = np.linalg.qr(rng.normal(size=(50, 3, 3)))[0]
        V = np.linalg.qr(rng.normal(size=(50, 4, 4)))[0]
        S = np.zeros((50, 3, 4))
        S[:, 0, 0], S[:, 1, 1], S[:, 2, 2] = 0.1, 0.03, 0.1 * smin
        s1, s2 = manipulability(U @ S @ V)
        np.testing.assert_allclose(s1, smin, rtol=1e-6, atol=1e-15)
        np.testing.assert_allclose(s2, 0.1 * 0.03 * 0.1 * smin, rtol=1e-6, atol=1e-18)
    z1, z2 = manipulability(np.zeros((2, 3, 4)))
    assert np.all(z1 == 0) and np.all(z2 == 0)


def _tiny():
    return {"name": "tiny", "units": {"length": "mm", "angle": "deg"},
            "joints": [{"name": "a", "lower": -90, "upper": 90}, {"name": "b", "lower": 0, "upper": 90}],
            "couplings": {"c": {"b": 0.5}},
            "fingers": [{"name": "index", "base": [["tx", 10]],
                         "links": [{"joint": "a", "alpha": 90, "a": 0}, {"joint": "b", "a": 40}, {"joint": "c", "a": 30}]}]}


def test_coupling_chain_rule_and_tiny_model():
    h = hand_from_dict(_tiny())
    q = np.array([[0.0, np.pi / 2]])
    # b = 90 deg, c = 45 deg in the plane of the finger
    tip = h.fingertips(q)[0, 0]
    x = 0.010 + 0.040 * np.cos(np.pi / 2) + 0.030 * np.cos(3 * np.pi / 4)
    z = 0.040 * np.sin(np.pi / 2) + 0.030 * np.sin(3 * np.pi / 4)
    np.testing.assert_allclose(tip, [x, 0, z], atol=1e-12)
    assert h.check() == []


@pytest.mark.parametrize("path,value,match", [
    (("joints", 0, "lower"), "x", r"joints\[0\]\.lower: expected a finite number"),
    (("joints", 1, "upper"), -10, r"joints\[1\]\.upper"),
    (("fingers", 0, "links", 1, "joint"), "nope", r"fingers\[0\]\.links\[1\]\.joint"),
    (("fingers", 0, "base"), [["tq", 3]], r"fingers\[0\]\.base\[0\]"),
    (("couplings", "c"), {"zz": 1}, r"couplings\.c\.terms\.zz"),
    (("units", "length"), "inch", r"units\.length"),
    (("fingers", 0, "name"), "indx", r"fingers\[0\]\.name: expected a finger name \(thumb, index, middle, ring, little; finger6"),
])
def test_validation_errors_name_the_field(path, value, match):
    d = _tiny()
    node = d
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    with pytest.raises(HandModelError, match=match):
        hand_from_dict(d, source="tiny.json")


def test_a_misspelt_finger_fails_on_load_not_silently_in_retargeting(run_cli, tmp_path):
    # a finger 'indx' used to pass `hands show` (check ok) and then drop out of `fit retarget` without a word
    d = json.loads((resource_dir("hands") / "dexmart.json").read_text())
    d["fingers"][1]["name"] = "indx"
    p = tmp_path / "mine.json"
    p.write_text(json.dumps(d))
    for args in (("hands", "show", str(p)), ("fit", "retarget", "--fingertips", str(tmp_path / "none.csv"), "--robot", str(p),
                                             "--out", str(tmp_path / "ds"))):
        code, out, err = run_cli(*args)
        msg = " ".join(err.split())
        assert code != 0 and f"{p}: field fingers[1].name: expected a finger name (thumb, index, middle, ring, little" in msg, args
        assert "found 'indx'" in msg and len(err.strip().splitlines()) == 1, err
    assert load_hand("modular6").fingers[-1] == "finger6"   # a finger beyond the five keeps its name


def test_coupling_option_makes_a_joint_follow_and_maps_back():
    d = _tiny()
    d["joints"].append({"name": "e", "lower": 0, "upper": 90})
    d["fingers"][0]["links"].append({"joint": "e", "a": 20})
    d["coupling_options"] = {"e_follows_b": {"description": "e = b/2 + 10 deg", "couplings": {"e": {"terms": {"b": 0.5}, "offset": 10}}}}
    h = hand_from_dict(d)
    c = h.with_couplings("e_follows_b")
    assert c.joint_names == ("a", "b") and h.with_couplings("e_follows_b") is c   # cached: IK seed tables built once
    qc = np.array([[0.3, 1.0], [-0.2, 0.4]])
    full = c.full_q(qc)
    np.testing.assert_allclose(full, np.column_stack([qc, 0.5 * qc[:, 1] + np.deg2rad(10)]))
    np.testing.assert_allclose(c.fingertips(qc), h.fingertips(full), atol=1e-15)
    assert c.check() == [] and h.scaled({"index": 0.2}).with_couplings("e_follows_b").n_joints == 2
    with pytest.raises(HandModelError, match="no coupling option 'nope'.*options: e_follows_b"):
        h.with_couplings("nope")
    # human24 declares DIP = 2/3·PIP as data
    hc = load_hand("human24").with_couplings("dip_pip")
    assert hc.n_joints == 20 and "index_dip" not in hc.joint_names
    q = hc.full_q(hc.mid())
    assert q[0, HUMAN24_JOINTS.index("ring_dip")] == pytest.approx(2 / 3 * q[0, HUMAN24_JOINTS.index("ring_pip")])


@pytest.mark.parametrize("option,match", [
    ({"description": "x"}, r"coupling_options\.o: expected an object with a 'description'"),
    ({"description": "x", "couplings": {"zz": {"a": 1}}}, r"coupling_options\.o\.couplings\.zz: expected an independent joint"),
    ({"description": "x", "couplings": {"b": {"q": 1}}}, r"coupling_options\.o\.couplings\.b\.terms\.q"),
    ({"description": "x", "couplings": {"a": {"b": 1}, "b": {"a": 1}}}, r"coupling_options\.o\.couplings\.a\.terms\.b: expected a joint this option leaves"),
])
def test_coupling_option_errors_name_the_field(option, match):
    d = _tiny()
    d["coupling_options"] = {"o": option}
    with pytest.raises(HandModelError, match=match):
        hand_from_dict(d, source="tiny.json")


def test_load_from_path_and_unknown_name(tmp_path):
    p = tmp_path / "tiny.json"
    p.write_text(json.dumps(_tiny()))
    assert load_hand(p).name == "tiny"
    bad = tmp_path / "bad.json"
    bad.write_text("{\n  nope")
    with pytest.raises(HandModelError, match=r"bad.json:2"):
        load_hand(bad)
    with pytest.raises(HandModelError, match="human24"):
        load_hand("no_such_hand")


def _unfolded(ch):
    """The chain with its FK run over its own steps (frame marks and all): the FK before ``fk_steps``."""
    from dataclasses import replace

    slow = replace(ch)
    object.__setattr__(slow, "fk_steps", tuple(ch.steps))
    return slow


_TOY_URDF = """<robot name="toy">
  <link name="palm"/>
  <link name="a1"/><link name="a2"/><link name="a_tip"/>
  <link name="b1"/><link name="b2"/><link name="b_tip"/>
  <joint name="a_j1" type="revolute"><parent link="palm"/><child link="a1"/><origin xyz="0.02 0 0.05" rpy="0 0.3 0"/><axis xyz="0 1 0"/><limit lower="-0.5" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="a_j2" type="revolute"><parent link="a1"/><child link="a2"/><origin xyz="0 0.01 0.04" rpy="0.1 0 0.2"/><axis xyz="1 0 0"/><limit lower="-0.5" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="a_t" type="fixed"><parent link="a2"/><child link="a_tip"/><origin xyz="0.0037 0.0091 0.0297"/></joint>
  <joint name="b_j1" type="revolute"><parent link="palm"/><child link="b1"/><origin xyz="-0.02 0 0.05" rpy="0.2 0 0"/><axis xyz="0 -1 0"/><limit lower="-0.5" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="b_j2" type="revolute"><parent link="b1"/><child link="b2"/><origin xyz="0.0071 0.0133 0.0419"/><axis xyz="0 0 -1"/><limit lower="-0.5" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="b_t" type="fixed"><parent link="b2"/><child link="b_tip"/><origin xyz="0 0 0.03" rpy="0 0 1.0"/></joint>
</robot>
"""


def _same_fk(h, seed):
    q = np.random.default_rng(seed).uniform(h.lower, h.upper, (129, h.n_joints))
    for ch in h.chains:
        for axes in (False, True):
            a, b = h._chain_fk(ch, q, want_axes=axes), h._chain_fk(_unfolded(ch), q, want_axes=axes)
            assert np.array_equal(a[0], b[0]), ch.finger
            if axes:
                assert np.array_equal(a[2], b[2]) and np.array_equal(a[3], b[3]), ch.finger


def test_fk_over_the_folded_steps_gives_the_same_bits(tmp_path):
    """FK without link frames runs over ``Chain.fk_steps`` (frame marks dropped, the signed-permutation transforms of
    URDF joint axes folded into their neighbours, before and after): the same tips, joint axes and origins, bit for
    bit, on a URDF hand with tilted joint origins and axes along ±x, ±y, ±z, with fewer fixed transforms to apply,
    and on every shipped hand."""
    u = tmp_path / "toy.urdf"
    u.write_text(_TOY_URDF)
    h = load_hand(u)
    _same_fk(h, 1)
    assert all(sum(s.kind == "M" for s in c.fk_steps) < sum(s.kind == "M" for s in c.steps) for c in h.chains)
    for name in list_hands():
        _same_fk(load_hand(name), 3)


def test_fk_over_the_folded_steps_of_urdf_hands(shared_data):
    """The same for the dex-urdf hands (Allegro, Shadow, LEAP, ...), whose every joint axis is such a transform."""
    import glob

    urdfs = sorted(glob.glob(str(shared_data / "dex-urdf" / "*" / "*right.urdf")))
    assert urdfs
    for u in urdfs:
        h = load_hand(u)
        q = np.random.default_rng(2).uniform(h.lower, h.upper, (129, h.n_joints))
        for ch in h.chains:
            a, b = h._chain_fk(ch, q, want_axes=True), h._chain_fk(_unfolded(ch), q, want_axes=True)
            assert all(np.array_equal(x, y) for x, y in zip((a[0], a[2], a[3]), (b[0], b[2], b[3]))), (u, ch.finger)
            assert len(ch.fk_steps) < len(ch.steps)
