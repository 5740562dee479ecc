"""Retargeting against dex-retargeting on every mode (run alone: python bench/bench_retarget.py).

For the Allegro and Shadow URDFs (../shared/data/dex-urdf) both tools get the same targets:

* position: a smooth 10,000-frame fingertip sequence — FK of a piecewise-linear interpolation between random
  in-limit key postures (fixed seed), so every target is reachable; jumps in the output are the solver's;
* vector and dexpilot: a human hand sequence — human24 FK of the sample glove data (the first 10,000 frames,
  ``handpipe ingest glove sample_data/glove``) as keypoints in metres, wrist at the origin, rotated into the
  robot's hand frame by the open-hand match (the wrist and the five tips: what both tools' vector and DexPilot
  configs use), scaled by dex-retargeting's own scaling factor (Allegro 1.6, Shadow 1.2) in both tools.

Columns: frames/s of the whole command in a fresh process (start-up, reading the targets, writing the joints
included: ``handpipe fit retarget`` vs a script that builds dex-retargeting's SeqRetargeting and runs it; handpipe's
compiled URDF read from its model cache, as on every run after the first with that file — the first, with an empty
cache, is printed below the table for position), frames/s
in-process (the retargeting call only), the objective's own error (median over frames of the largest vector
error, mm: position = fingertip residual; vector = |s·human − robot| of the wrist → tip vectors; dexpilot = the
same over its pinch-projected vectors), jumps (frame-to-frame joint steps > 0.1 rad) and the pinch distance error
(median |robot − s·human| thumb–finger distance, mm).  Every error is measured with handpipe's FK of each tool's
joints (equal to yourdfpy's, tests/test_urdf.py).

Run: ``make bench-retarget`` (handpipe from .venv).  dex-retargeting is no dependency of handpipe (not in
pyproject.toml / uv.lock) and runs from its own venv, ``.venv-peer`` (``make peer-venv`` once: a CPU torch, then
dex_retargeting; ``make install`` leaves it alone); another interpreter with ``--peer-python`` or
HANDPIPE_PEER_PYTHON.  Without it the peer's rows are skipped with a message.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PEER_PYTHON = Path(os.environ.get("HANDPIPE_PEER_PYTHON", REPO / ".venv-peer" / "bin" / "python"))
SHARED = Path(os.environ.get("HANDPIPE_SHARED_DATA", REPO.parent / "shared" / "data"))
URDFS = {"allegro": SHARED / "dex-urdf" / "allegro_hand" / "allegro_hand_right.urdf",
         "shadow": SHARED / "dex-urdf" / "shadow_hand" / "shadow_hand_right.urdf"}
DEX_SCALING = {"allegro": 1.6, "shadow": 1.2}  # dex-retargeting's teleop configs
KP_INDEX = {"wrist": 0, "thumb": 4, "index": 8, "middle": 12, "ring": 16, "little": 20}


def smooth_sequence(hand, n: int, keys: int = 40, seed: int = 0) -> np.ndarray:
    return hand.random_path(n, keys, seed)


def _jumps(q: np.ndarray) -> int:
    """Frame-to-frame joint steps above 0.1 rad."""
    return int((np.abs(np.diff(q, axis=0)).max(axis=1) > 0.1).sum())


def human_sequence(n: int, work: Path) -> np.ndarray:
    """(n, 5, 3) human24 fingertips (m, human hand frame) of the sample glove data, as one stream."""
    from handpipe.pipeline import io
    from handpipe.schemas import HUMAN24_JOINTS
    from handpipe.stages.handmodel import load_hand

    ds = work / "glove_ds"
    if not (ds / "glove").exists():
        subprocess.run([sys.executable, "-m", "handpipe.pipeline", "ingest", "glove", str(REPO / "sample_data" / "glove"),
                        "--out", str(ds)], check=True, capture_output=True)
    g = io.read_table(ds / "glove").sort_values(["subject", "session", "trial", "frame"], kind="stable")
    q = g[list(HUMAN24_JOINTS)].to_numpy(dtype=float)
    q = np.concatenate([q] * int(np.ceil(n / len(q))))[:n]
    return load_hand("human24").fingertips(q)


# --------------------------------------------------------------------------- dex-retargeting worker (fresh process)
def dex_worker(a) -> int:
    """Build dex-retargeting's retargeter for one mode and run it over the targets; prints the in-process time."""
    from dex_retargeting.optimizer import DexPilotOptimizer, PositionOptimizer, VectorOptimizer
    from dex_retargeting.robot_wrapper import RobotWrapper
    from dex_retargeting.seq_retarget import SeqRetargeting

    spec = json.loads(Path(a.spec).read_text())
    X = np.load(a.targets)
    robot = RobotWrapper(spec["urdf"])
    names = list(robot.dof_joint_names)
    target_joints = spec["joints"]
    fixed_names = [n for n in names if n not in target_joints]
    fixed = np.array([spec["fixed"].get(n, 0.0) for n in fixed_names])
    if a.mode == "position":
        opt = PositionOptimizer(robot, target_joints, target_link_names=spec["tips"],
                                target_link_human_indices=np.arange(len(spec["tips"])), huber_delta=0.02, norm_delta=4e-3)
    elif a.mode == "vector":
        opt = VectorOptimizer(robot, target_joints, target_origin_link_names=[spec["root"]] * len(spec["tips"]),
                              target_task_link_names=spec["tips"],
                              target_link_human_indices=np.array([[0] * len(spec["tips"]), spec["kp"]]),
                              huber_delta=0.02, norm_delta=4e-3, scaling=spec["scaling"])
    else:
        opt = DexPilotOptimizer(robot, target_joints, spec["tips"], spec["root"],
                                target_link_human_indices=None, huber_delta=0.03, norm_delta=4e-3,
                                scaling=spec["scaling"])
        # its default human indices are 0, 4, 8, 12, 16 (wrist, thumb … ring tips); the keypoint arrays of this
        # benchmark put each robot finger's human tip at those slots in finger order
    seq = SeqRetargeting(opt, has_joint_limits=True)
    idx = opt.target_link_human_indices
    t0 = time.perf_counter()
    out = np.empty((len(X), len(names)))
    for i, x in enumerate(X):
        ref = x[idx] if a.mode == "position" else x[idx[1]] - x[idx[0]]
        out[i] = seq.retarget(ref, fixed_qpos=fixed)
    dt = time.perf_counter() - t0
    order = [names.index(n) for n in spec["joints"]]
    np.save(a.out, out[:, order])
    print(json.dumps({"solve_s": dt}))
    return 0


# --------------------------------------------------------------------------- measurements
def palm_in_root(hand) -> np.ndarray:
    """4 × 4 pose of handpipe's hand frame (the palm link) in the URDF root frame, joints above it as handpipe
    holds them (zero, clipped into the limits)."""
    import yourdfpy

    u = yourdfpy.URDF.load(hand.source, build_scene_graph=True, load_meshes=False)
    cfg = {}
    for j in u.robot.joints:
        if j.type != "fixed" and j.mimic is None:
            lo = j.limit.lower if j.limit is not None and j.limit.lower is not None else -np.inf
            hi = j.limit.upper if j.limit is not None and j.limit.upper is not None else np.inf
            cfg[j.name] = float(np.clip(0.0, lo, hi))
    u.update_cfg(cfg)
    return u.get_transform(frame_to=hand.meta["base_link"], frame_from=u.base_link), cfg, u.base_link


def metrics(hand, q, mode, tips_target, human, s, fingers):
    """Objective error, jumps and pinch error of joint trajectory q (N, n)."""
    from handpipe.stages import retarget as rt

    tips = hand.fingertips(q)[:, [hand.fingers.index(f) for f in fingers]]
    if mode == "position":
        err = np.linalg.norm(tips - tips_target, axis=2).max(axis=1)
        hum = tips_target
    else:
        pts = {"wrist": np.zeros((len(q), 3)), **{f"{f}_tip": human[:, j] for j, f in enumerate(fingers)}}
        ob = rt.build_objective(mode, _cfg(hand, s), hand, pts, np.eye(3), tips, fingers, np.r_[0, np.ones(len(q) - 1, int)])
        from handpipe.stages.ik import robot_vectors
        e = np.linalg.norm(robot_vectors(hand, ob.tasks, q) - ob.targets, axis=2)
        err = e.max(axis=1)
        hum = s * human
    th = fingers.index("thumb")
    pe = [np.abs(np.linalg.norm(tips[:, j] - tips[:, th], axis=1) - np.linalg.norm(hum[:, j] - hum[:, th], axis=1))
          for j in range(len(fingers)) if j != th]
    return {"err_mm": float(np.median(err) * 1e3), "jumps": _jumps(q), "pinch_mm": float(np.median(pe) * 1e3)}


def _cfg(hand, s):
    from handpipe.stages.retarget_config import load_config

    cfg = load_config(hand)
    cfg["vector"]["scaling"] = s
    cfg["dexpilot"]["scaling"] = s
    return cfg


def handpipe_cmd() -> list[str]:
    """The ``handpipe`` entry point of this interpreter's venv (what a user runs), else ``python -m``."""
    exe = Path(sys.executable).with_name("handpipe")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "handpipe.pipeline"]


def run_hand(key: str, n: int, work: Path, peer: Path | None, human_tips: np.ndarray, repeat: int = 1) -> list[dict]:
    import pandas as pd

    from handpipe.stages import retarget as rt
    from handpipe.stages.handmodel import load_hand

    hand = load_hand(URDFS[key])
    fingers = list(hand.fingers)
    s = DEX_SCALING[key]
    T_root, wrist_cfg, root = palm_in_root(hand)
    human24 = load_hand("human24")
    R, _, _ = rt.open_hand_alignment(human24, hand, fingers)
    human = human_tips[:, [human24.fingers.index(f) for f in fingers]] @ R.T  # (n, F, 3) robot frame
    q_true = smooth_sequence(hand, n)
    tips_pos = hand.fingertips(q_true)
    rows = []
    ids = {"subject": ["S1"] * n, "sample": np.arange(n), "trial": ["t1"] * n, "frame": np.arange(n)}
    cfg_path = work / f"{key}.config.json"
    cfg_path.write_text(json.dumps({"vector": {"scaling": s}, "dexpilot": {"scaling": s}}))
    for mode in ("position", "vector", "dexpilot"):
        src = tips_pos if mode == "position" else human
        d = dict(ids)
        for j, f in enumerate(fingers):
            for k, a in enumerate("xyz"):
                d[f"{f}_tip_{a}"] = src[:, j, k]
        df = pd.DataFrame(d)
        tfile = work / f"{key}_{mode}.parquet"
        df.to_parquet(tfile)
        # handpipe in-process: the stage call the command makes (solve + table), best of two
        dt = np.inf
        for _ in range(2):
            t0 = time.perf_counter()
            tab = rt.retarget_frame(hand, df, fingers, src, objective=mode, config=_cfg(hand, s))
            dt = min(dt, time.perf_counter() - t0)
        q = tab[list(hand.joint_names)].to_numpy()
        # handpipe whole command, fresh process; the compiled URDF is in the model cache (the bench's own, filled by
        # the load_hand above: any run after the first with this file); position also once with an empty cache
        out_ds = work / f"ds_{key}_{mode}"
        cmd = [*handpipe_cmd(), "fit", "retarget", "--fingertips", str(tfile), "--robot", str(hand.source),
               "--objective", mode, "--align", "none", "--no-scale", "--config", str(cfg_path), "--out", str(out_ds),
               "--force"]
        cold = None
        if mode == "position":
            env = {**os.environ, "HANDPIPE_CACHE_DIR": tempfile.mkdtemp(dir=work)}
            t0 = time.perf_counter()
            p = subprocess.run(cmd, capture_output=True, text=True, env=env)
            cold = n / (time.perf_counter() - t0)
            if p.returncode:
                raise RuntimeError(p.stderr[-2000:])
        def ours(cmd: list[str] = cmd) -> float:
            t0 = time.perf_counter()
            p = subprocess.run(cmd, capture_output=True, text=True)
            if p.returncode:
                raise RuntimeError(p.stderr[-2000:])
            return time.perf_counter() - t0

        walls = [ours()]
        rows.append(_done({"tool": "handpipe", "hand": key, "mode": mode, "frames": n, "cmd_fps": n / walls[0],
                           "inproc_fps": n / dt, **metrics(hand, q, mode, tips_pos, human, s, fingers),
                           **({"cold_cmd_fps": cold} if cold else {})}))
        if peer is None:
            continue
        # dex-retargeting: targets in the URDF root frame as (n, 21, 3) keypoint arrays
        X = np.full((n, 21, 3), 0.0)
        P = src @ T_root[:3, :3].T + (T_root[:3, 3] if mode == "position" else 0.0)
        if mode == "position":
            X = P
        else:
            for j, f in enumerate(fingers):
                X[:, (4 * (j + 1)) if mode == "dexpilot" else KP_INDEX[f]] = P[:, j]
        np.save(work / "X.npy", X)
        spec = {"urdf": str(hand.source), "joints": list(hand.joint_names), "tips": [hand.meta["tips"][f] for f in fingers],
                "root": hand.meta["base_link"] if mode != "position" else root, "scaling": s,
                "kp": [KP_INDEX[f] for f in fingers], "fixed": wrist_cfg}
        (work / "spec.json").write_text(json.dumps(spec))
        argv = [str(peer), __file__, "--dex-worker", mode, "--spec", str(work / "spec.json"),
                "--targets", str(work / "X.npy"), "--out", str(work / "qd.npy")]

        def theirs(argv: list[str] = argv) -> tuple[float, subprocess.CompletedProcess]:
            t0 = time.perf_counter()
            p = subprocess.run(argv, capture_output=True, text=True)
            return time.perf_counter() - t0, p

        wall, p = theirs()
        if p.returncode:
            rows.append(_done({"tool": "dex-retargeting", "hand": key, "mode": mode,
                               "error": p.stderr.strip().splitlines()[-1][:160]}))
            continue
        solve = json.loads(p.stdout.strip().splitlines()[-1])["solve_s"]
        qd = np.load(work / "qd.npy")
        peer_walls = [wall]
        # more rounds, the two tools in turn (peer first, then handpipe): a drift of the machine's speed hits both;
        # the whole-command rates are the medians
        for _ in range(repeat - 1):
            w, p = theirs()
            if p.returncode:
                raise RuntimeError(p.stderr[-2000:])
            peer_walls.append(w)
            walls.append(ours())
        hp_row = next(r for r in reversed(rows) if r["tool"] == "handpipe" and r["mode"] == mode)
        hp_row["cmd_fps"] = n / float(np.median(walls))
        rows.append(_done({"tool": "dex-retargeting", "hand": key, "mode": mode, "frames": n,
                           "cmd_fps": n / float(np.median(peer_walls)), "inproc_fps": n / solve,
                           **metrics(hand, qd, mode, tips_pos, human, s, fingers)}))
        if repeat > 1:
            print(f"  {key} {mode}: whole-command walls (s) handpipe {', '.join(f'{w:.2f}' for w in walls)}; "
                  f"dex-retargeting {', '.join(f'{w:.2f}' for w in peer_walls)}", flush=True)
    return rows


HEADER = (f"{'hand':<8} {'mode':<9} {'tool':<16} {'frames':>6} {'cmd f/s':>8} {'in-proc f/s':>11} {'obj err mm':>10} "
          f"{'jumps':>6} {'pinch err mm':>12}")


def _row(r: dict) -> str:
    if "error" in r:
        return f"{r['hand']:<8} {r['mode']:<9} {r['tool']:<16} not run: {r['error']}"
    return (f"{r['hand']:<8} {r['mode']:<9} {r['tool']:<16} {r['frames']:>6} {r['cmd_fps']:>8.0f} {r['inproc_fps']:>11.0f} "
            f"{r['err_mm']:>10.4f} {r['jumps']:>6} {r['pinch_mm']:>12.3f}")


def _done(r: dict) -> dict:
    print("  " + _row(r), file=sys.stderr, flush=True)  # each row as it is measured (a long run on a shared host)
    return r


def peer_python(path: Path) -> Path | None:
    """The peer's interpreter if it can import dex_retargeting, else None with a message saying how to set it up."""
    if not path.exists():
        print(f"dex-retargeting rows skipped: {path} not found (run `make peer-venv` once, or pass --peer-python)")
        return None
    p = subprocess.run([str(path), "-c", "import dex_retargeting.optimizer"], capture_output=True, text=True)
    if p.returncode:
        err = (p.stderr.strip().splitlines() or ["?"])[-1]
        print(f"dex-retargeting rows skipped: {path} cannot import dex_retargeting ({err}); run `make peer-venv`")
        return None
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--no-dex", action="store_true", help="skip the dex-retargeting rows")
    ap.add_argument("--peer-python", type=Path, default=PEER_PYTHON,
                    help="interpreter with dex_retargeting (default .venv-peer/bin/python: make peer-venv)")
    ap.add_argument("--hands", default="allegro,shadow")
    ap.add_argument("--repeat", type=int, default=1,
                    help="whole-command runs of each tool per mode, in turn; the table gives the medians")
    ap.add_argument("--dex-worker", choices=("position", "vector", "dexpilot"), help=argparse.SUPPRESS)
    ap.add_argument("--spec", help=argparse.SUPPRESS)
    ap.add_argument("--targets", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.dex_worker:
        a.mode = a.dex_worker
        return dex_worker(a)
    peer = None if a.no_dex else peer_python(a.peer_python)
    load0 = os.getloadavg()[0]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        # a model cache of the bench's own (stages/urdf_hand.py), not the user's ~/.cache/handpipe
        os.environ["HANDPIPE_CACHE_DIR"] = str(work / "model-cache")
        human = human_sequence(a.frames, work)
        for key in a.hands.split(","):
            if not URDFS[key].exists():
                print(f"({URDFS[key]} not found: set HANDPIPE_SHARED_DATA)")
                continue
            rows += run_hand(key, a.frames, work, peer, human, a.repeat)
    print(HEADER)
    for r in rows:
        print(_row(r))
    for r in rows:
        if r.get("cold_cmd_fps"):
            print(f"{r['hand']} {r['mode']}: whole command with an empty model cache (the first run with this URDF): "
                  f"{r['cold_cmd_fps']:.0f} f/s")
    print(f"(host: {os.cpu_count()} cpus, load average {load0:.1f} at start, {os.getloadavg()[0]:.1f} at end)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
