"""Speed of `handpipe report`: Rerun logging (glove series, human24 skeleton, synergies) and the HTML report.

Standalone: `.venv/bin/python bench/bench_report.py [--frames 20000,100000]`. Prints one row per size:
seconds to log the recording (and its size), seconds for the HTML report, frames per second.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import rerun as rr  # noqa: E402

from handpipe.stages import report_html, viz_rerun  # noqa: E402
from handpipe.stages.handmodel import load_hand  # noqa: E402


def make_glove(n: int, n_trials: int = 20, seed: int = 0) -> pd.DataFrame:
    hand = load_hand("human24")
    rng = np.random.default_rng(seed)
    q = hand.random_q(n, rng)
    d = pd.DataFrame(q, columns=list(hand.joint_names))
    per = n // n_trials
    trial = np.minimum(np.arange(n) // per, n_trials - 1)
    d.insert(0, "subject", np.where(trial % 2 == 0, "S01", "S02"))
    d.insert(1, "session", "1")
    d.insert(2, "trial", [f"t{i:02d}" for i in trial])
    frame = np.arange(n) - trial * per
    d.insert(3, "frame", frame)
    d.insert(4, "t", frame / 100.0)
    d.insert(5, "grasp", "circular_power")
    d.insert(6, "object", "mug")
    d.insert(7, "phase", np.where(frame < per // 3, "reach", np.where(frame < 2 * per // 3, "grasp", "release")))
    d["wrist_fe"] = 0.0
    d["wrist_aa"] = 0.0
    d["estimated"] = ""
    return d


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", default="10000,100000")
    args = ap.parse_args()
    from test_report import synergy_tables  # synthetic fit tables of the tests

    print(f"{'frames':>8} {'log s':>7} {'rrd MB':>7} {'frames/s':>10} {'html s':>7}")
    for n in (int(x) for x in args.frames.split(",")):
        g = make_glove(n)
        fits = {"glove": synergy_tables(g)}
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "b.rrd"
            t0 = time.perf_counter()
            rec = rr.RecordingStream("handpipe", recording_id="bench")
            rec.save(path)
            res = viz_rerun.log_dataset(rec, {"glove": g}, fits=fits, load_hand=load_hand)
            rec.send_blueprint(viz_rerun.make_blueprint(res))
            rec.flush()
            rec.disconnect()
            t_log = time.perf_counter() - t0
            size = path.stat().st_size / 1e6
            t0 = time.perf_counter()
            report_html.build_report({"dataset": "bench"}, {"glove": g}, fits=fits)
            t_html = time.perf_counter() - t0
        print(f"{n:>8} {t_log:>7.2f} {size:>7.1f} {n / t_log:>10.0f} {t_html:>7.2f}")


if __name__ == "__main__":
    main()
