"""Retargeting round trips: random in-limit poses → FK fingertips → IK → fingertip residual (fixed seeds)."""
from __future__ import annotations

import numpy as np
import pytest

from handpipe.stages.handmodel import list_hands, load_hand
from handpipe.stages.retarget import joint_map, sequence_positions, solve_ik, solve_sequence

N = 400


def _check(r, label):
    med, p99 = np.median(r.residual), np.percentile(r.residual, 99)
    assert med < 1e-4, f"{label}: median residual {med * 1e3:.4f} mm"
    assert p99 < 1e-3, f"{label}: p99 residual {p99 * 1e3:.4f} mm"
    assert r.reached.mean() >= 0.99, label


@pytest.mark.parametrize("name", [h for h in list_hands()])
def test_round_trip_every_shipped_model(name):
    h = load_hand(name)
    q = h.random_q(N, 7)
    tips = h.fingertips(q)
    r = solve_ik(h, tips, h.fingers)
    _check(r, name)
    assert np.all(r.q >= h.lower - 1e-12) and np.all(r.q <= h.upper + 1e-12), "joint limits honoured"
    np.testing.assert_allclose(h.fingertips(r.q), tips, atol=1e-3)


def test_non_redundant_fingers_recover_the_joints():
    # DEXMART fingers: 3 variables for a 3-D fingertip → the joints themselves come back
    h = load_hand("dexmart")
    q = h.random_q(N, 3, margin=0.05)
    r = solve_ik(h, h.fingertips(q), h.fingers)
    err = np.abs(r.q - q)
    assert np.median(err) < 1e-5 and np.percentile(err, 95) < 1e-3


def test_coupled_joints_stay_coupled():
    h = load_hand("dexmart")
    q = h.random_q(100, 4)
    r = solve_ik(h, h.fingertips(q), h.fingers)
    cj = h.chain_joints(r.q)
    for f in h.fingers:
        np.testing.assert_array_equal(cj[f"{f}_dist"], cj[f"{f}_med"])
    # single-motor modular hand: every joint equals the motor
    m = load_hand("modular3")
    qm = m.random_q(50, 1)
    rm = solve_ik(m, m.fingertips(qm), m.fingers)
    np.testing.assert_allclose(rm.q, qm, atol=1e-4)


def test_unreachable_target_flagged_and_closest_pose():
    h = load_hand("dexmart")
    q = h.random_q(20, 5)
    tips = h.fingertips(q)
    far = tips.copy()
    far[:10, 1] += np.array([0.5, 0.0, 0.0])  # 50 cm away from the index finger's workspace
    r = solve_ik(h, far, h.fingers)
    assert not r.reached[:10].any() and r.reached[10:].all()
    assert np.all(r.residual[:10] > 0.2)
    # the other fingers are still solved exactly
    assert np.all(np.delete(r.finger_err[:10], 1, axis=1) < 1e-4)
    # closest pose: no sampled in-limit configuration gets the index tip closer than the solver did
    qs = h.random_q(20000, 9)
    best = np.min(np.linalg.norm(h.fingertips(qs)[:, 1][None] - far[:10, 1][:, None], axis=2), axis=1)
    assert np.all(r.finger_err[:10, 1] <= best + 1e-6)


def test_clik_jacobian_transpose_converges():
    h = load_hand("dexmart")
    q = h.random_q(40, 8)
    r = solve_ik(h, h.fingertips(q), h.fingers, method="clik")
    assert np.median(r.residual) < 1e-4 and np.percentile(r.residual, 95) < 1e-3


def _smooth(h, n, seed):
    keys = h.random_q(6, seed, margin=0.1)
    s = np.linspace(0, 5, n)
    i0 = np.minimum(np.floor(s).astype(int), 4)
    w = (s - i0)[:, None]
    return keys[i0] * (1 - w) + keys[i0 + 1] * w


def test_sequence_warm_start_smooth_trajectory():
    h = load_hand("human24")
    q = _smooth(h, 600, 2)
    seq = np.repeat([0, 1], 300)
    r = solve_sequence(h, h.fingertips(q), h.fingers, seq)
    assert np.median(r.residual) < 1e-4 and r.residual.max() < 1e-3
    # warm-started frames need fewer iterations than the same frames solved independently
    cold = solve_ik(h, h.fingertips(q), h.fingers)
    assert r.iterations.mean() < cold.iterations.mean()
    # non-redundant fingers: the joint trajectory itself comes back, continuous
    d = load_hand("dexmart")
    qd = _smooth(d, 500, 3)
    rd = solve_sequence(d, d.fingertips(qd), d.fingers, np.zeros(500))
    err = np.abs(rd.q - qd)
    assert np.median(err) < 1e-5 and np.percentile(err, 99) < 1e-3 and err.max() < 0.05  # near-singular poses: 1 µm ↔ 10 mrad


def test_subset_of_fingers_and_sequence_positions():
    h = load_hand("human24")
    q = h.random_q(50, 1)
    tips = h.fingertips(q)[:, [0, 1]]
    r = solve_ik(h, tips, ["thumb", "index"])
    assert r.finger_err.shape == (50, 2) and np.median(r.residual) < 1e-4
    # untargeted fingers keep their start (middle of the ranges)
    mid = h.joint_names.index("ring_pip")
    np.testing.assert_allclose(r.q[:, mid], h.mid()[mid])
    np.testing.assert_array_equal(sequence_positions(np.array([3, 3, 3, 1, 1, 4])), [0, 1, 2, 0, 1, 0])


def test_joint_map_linear_and_clipped():
    h = load_hand("dexmart")
    src = ["a", "b"]
    qh = np.array([[0.1, 0.2], [3.0, -1.0]])
    q = joint_map(qh, src, {"index_prox": {"terms": {"a": 1.0}}, "index_med": {"terms": {"a": 0.5, "b": 1.0}, "offset": 0.1}}, h)
    i, m = h.joint_names.index("index_prox"), h.joint_names.index("index_med")
    assert q[0, i] == pytest.approx(0.1) and q[0, m] == pytest.approx(0.05 + 0.2 + 0.1)
    assert q[1, i] == pytest.approx(h.upper[i]) and q[1, m] == pytest.approx(0.6)
