"""Retargeting throughput and accuracy on a smooth 10,000-frame fingertip sequence (run alone: python bench/bench_retarget.py).

The sequence is FK of a piecewise-linear interpolation between random in-limit key postures (fixed seed), so
every target is reachable.  Rows: handpipe DLS (warm-started sequence solve) for the Allegro URDF (4 fingertips)
and for DEXMART; when ``dex_retargeting`` is installed (``pip install '.[bench]'``), its position retargeting
(PositionOptimizer + SeqRetargeting, NLopt SLSQP) on the same Allegro URDF and the same targets, side by side.
Numbers: frames/s (wall clock of the solve only, after one warm-up; handpipe best of 3 runs, dex-retargeting best
of 2), fingertip residual median / p95 / max (mm), fraction of frames within 1 mm, and "jumps": frame-to-frame joint steps > 0.1 rad (the true motion stays under ~0.01
rad per frame; redundant fingers can switch between equivalent poses).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HANDPIPE_SHARED_DATA", REPO.parent / "shared" / "data"))
ALLEGRO = SHARED / "dex-urdf" / "allegro_hand" / "allegro_hand_right.urdf"


def smooth_sequence(hand, n: int, keys: int = 40, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    K = hand.lower + rng.random((keys, hand.n_joints)) * (hand.upper - hand.lower)
    s = np.linspace(0, keys - 1, n)
    i0 = np.minimum(np.floor(s).astype(int), keys - 2)
    w = (s - i0)[:, None]
    return K[i0] * (1 - w) + K[i0 + 1] * w


def _jumps(q: np.ndarray) -> int:
    """Frame-to-frame joint steps above 0.1 rad (the true sequence moves at most ~0.01 rad per frame)."""
    return int((np.abs(np.diff(q, axis=0)).max(axis=1) > 0.1).sum())


def bench_handpipe(hand, q, label: str, method: str = "dls", repeats: int = 3) -> dict:
    from handpipe.stages.retarget import solve_sequence

    targets = hand.fingertips(q)
    seq = np.zeros(len(q))
    solve_sequence(hand, targets[:300], hand.fingers, seq[:300], method=method)  # warm-up: seed tables, imports
    dt = np.inf
    for _ in range(repeats):  # best of a few runs: the host is shared, the minimum is the least disturbed
        t0 = time.perf_counter()
        r = solve_sequence(hand, targets, hand.fingers, seq, method=method)
        dt = min(dt, time.perf_counter() - t0)
    return {"solver": f"handpipe {method}", "hand": label, "frames": len(q), "frames_per_s": len(q) / dt,
            "median_mm": float(np.median(r.residual) * 1e3), "p95_mm": float(np.percentile(r.residual, 95) * 1e3),
            "max_mm": float(r.residual.max() * 1e3), "reached": float(r.reached.mean()), "jumps": _jumps(r.q)}


def bench_dex_retargeting(hand, q, label: str, repeats: int = 2) -> dict | None:
    """dex-retargeting's position retargeting of the same fingertip targets on the same URDF."""
    try:
        from dex_retargeting.optimizer import PositionOptimizer
        from dex_retargeting.robot_wrapper import RobotWrapper
        from dex_retargeting.seq_retarget import SeqRetargeting
    except Exception as e:  # not installed (optional bench extra) or a broken install
        return {"solver": "dex-retargeting", "hand": label, "error": f"{type(e).__name__}: {e}"}
    targets = hand.fingertips(q)
    tips = [hand.meta["tips"][f] for f in hand.fingers]
    robot = RobotWrapper(str(hand.source))
    names = list(robot.dof_joint_names)
    # targets in the URDF root frame (handpipe expresses them in the palm link; Allegro: the same link)
    base = hand.meta["base_link"]
    opt = PositionOptimizer(robot, names, target_link_names=tips, target_link_human_indices=np.arange(len(tips)),
                            huber_delta=0.02, norm_delta=4e-3)
    seq = SeqRetargeting(opt, has_joint_limits=True)
    seq.retarget(targets[0])  # warm-up
    dt = np.inf
    for _ in range(repeats):  # best of runs, as for handpipe; each run starts from a fresh warm-start state
        seq.reset()
        t0 = time.perf_counter()
        qd = np.array([seq.retarget(t) for t in targets])
        dt = min(dt, time.perf_counter() - t0)
    # their joint order → ours, then FK with our model (verified equal to yourdfpy in tests/test_urdf.py)
    order = [names.index(n) for n in hand.joint_names]
    reached = hand.fingertips(qd[:, order])
    err = np.linalg.norm(reached - targets, axis=2).max(axis=1)
    return {"solver": "dex-retargeting", "hand": label, "frames": len(q), "frames_per_s": len(q) / dt,
            "median_mm": float(np.median(err) * 1e3), "p95_mm": float(np.percentile(err, 95) * 1e3),
            "max_mm": float(err.max() * 1e3), "reached": float((err < 1e-3).mean()), "base": base,
            "jumps": _jumps(qd[:, order])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--no-dex", action="store_true", help="skip the dex-retargeting rows")
    ap.add_argument("--clik", action="store_true", help="also time Jacobian-transpose CLIK (slow: ~100x the iterations)")
    a = ap.parse_args(argv)
    from handpipe.stages.handmodel import load_hand

    rows = []
    hands = []
    if ALLEGRO.exists():
        hands.append((load_hand(ALLEGRO), "allegro (URDF, 4 tips)"))
    else:
        print(f"(Allegro URDF not found at {ALLEGRO}: set HANDPIPE_SHARED_DATA)")
    hands.append((load_hand("dexmart"), "dexmart (15 joints)"))
    for hand, label in hands:
        q = smooth_sequence(hand, a.frames)
        rows.append(bench_handpipe(hand, q, label))
        if a.clik:
            rows.append(bench_handpipe(hand, q[: max(100, a.frames // 20)], label, "clik", repeats=1))
        if not a.no_dex and hand.source.endswith(".urdf"):
            r = bench_dex_retargeting(hand, q, label)
            if r:
                rows.append(r)
    print(f"{'solver':<18} {'hand':<24} {'frames':>7} {'frames/s':>10} {'median mm':>10} {'p95 mm':>9} {'max mm':>9} {'reached':>8} {'jumps':>6}")
    for r in rows:
        if "error" in r:
            print(f"{r['solver']:<18} {r['hand']:<24} not run: {r['error']}")
            continue
        print(f"{r['solver']:<18} {r['hand']:<24} {r['frames']:>7} {r['frames_per_s']:>10.0f} {r['median_mm']:>10.5f} "
              f"{r['p95_mm']:>9.5f} {r['max_mm']:>9.4f} {r['reached']:>8.4f} {r['jumps']:>6}")
    print(f"(host: {os.cpu_count()} cpus, load average {os.getloadavg()[0]:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
