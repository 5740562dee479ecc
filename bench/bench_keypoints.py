"""Benchmark: 3D keypoints → joint angles (handpipe ingest keypoints + fit hand-model), whole commands.

A simulated session (``handpipe simulate --keypoints``, 2 subjects × 3 grasps at 50 Hz, 2 mm noise) is
ingested and fitted; every command runs in a fresh process and is timed as a whole (Python start-up
included), with its peak RSS (``wait4``).  Cases:

  ingest        handpipe ingest keypoints (CSV → keypoints, palm_pose, fingertips, subjects)
  fit           handpipe fit hand-model (defaults: 3 Hz smoothing, fingers + floating palm, 8 iterations)
  fit-rounds1   the same with --rounds 1 (fingers in the keypoint hand frame only)
  fit-smooth0   the same with --smooth-hz 0 (every frame on its own)
  glove         handpipe ingest glove of the same session (for scale: a glove table of the same frames)

The joint RMS error against the simulator's truth is printed next to each fit.

    .venv/bin/python bench/bench_keypoints.py [--subjects 2] [--grasps cylinder_d40:hold,sphere_d55:handle,pen:write]
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
HP = str(Path(sys.executable).with_name("handpipe"))


def run(args: list[str]) -> tuple[float, float]:
    """Seconds and peak RSS (MB) of one command in a fresh process."""
    t0 = time.perf_counter()
    p = subprocess.Popen([HP, "-q", *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, ru = os.wait4(p.pid, 0)
    dt = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"failed: handpipe {' '.join(args)}\n{p.stderr.read().decode()}")
    return dt, ru.ru_maxrss / 1024.0


def joint_rms(ds: Path, truth: pd.DataFrame) -> float:
    from handpipe.pipeline import io
    from handpipe.schemas import HUMAN24_JOINTS

    hm = io.read_table(ds / "hand_model")
    m = hm.merge(truth, on=["subject", "session", "trial", "frame"], suffixes=("", "_true"))
    e = m[list(HUMAN24_JOINTS)].to_numpy() - m[[f"{j}_true" for j in HUMAN24_JOINTS]].to_numpy()
    return float(np.rad2deg(np.sqrt(np.nanmean(e ** 2))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subjects", type=int, default=2)
    ap.add_argument("--grasps", default="cylinder_d40:hold,sphere_d55:handle,pen:write")
    a = ap.parse_args()
    d = Path(tempfile.mkdtemp(prefix="handpipe-bench-kp-"))
    try:
        sim = d / "session"
        run(["simulate", "--out", str(sim), "--subjects", str(a.subjects), "--grasps", a.grasps, "--no-rgbd", "--keypoints"])
        truth = pd.read_parquet(sim / "truth" / "joints.parquet")
        n = len(truth)
        print(f"load: {os.getloadavg()[0]:.2f} (1-min average; 2-core machine shared)")
        print(f"{'case':<14}{'frames':>8}{'s':>8}{'frames/s':>10}{'RSS MB':>9}{'joint RMS deg':>15}")
        rows = []
        ds = d / "ds"
        dt, rss = run(["ingest", "keypoints", str(sim / "keypoints"), "--out", str(ds)])
        rows.append(("ingest", dt, rss, ""))
        for case, extra in (("fit", []), ("fit-rounds1", ["--rounds", "1"]), ("fit-smooth0", ["--smooth-hz", "0"])):
            dt, rss = run(["fit", "hand-model", "--in", str(ds), "--force", *extra])
            rows.append((case, dt, rss, f"{joint_rms(ds, truth):.2f}"))
        dt, rss = run(["ingest", "glove", str(sim / "glove"), "--out", str(d / "g")])
        rows.append(("glove", dt, rss, ""))
        for case, dt, rss, err in rows:
            print(f"{case:<14}{n:>8}{dt:>8.1f}{n / dt:>10.0f}{rss:>9.0f}{err:>15}")
    finally:
        shutil.rmtree(d, ignore_errors=True)


if __name__ == "__main__":
    main()
