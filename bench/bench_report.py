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


def bench_dataset(ds: Path) -> None:
    """Wall time of each step of `handpipe report` on a real dataset (one process, --jobs 1)."""
    from handpipe.pipeline import cmd_report

    t0 = time.perf_counter()
    summary = cmd_report.robust_summary(ds)
    tables, robots, fits, comparisons = cmd_report.load_report_tables(ds, None, None, None)
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        res = cmd_report.write_rrd(Path(tmp) / "r.rrd", tables, robots, fits, image_stride=1, image_root=ds,
                                   app_id="bench", progress=lambda n: None)
        t2 = time.perf_counter()
        size = (Path(tmp) / "r.rrd").stat().st_size / 1e6
        cmd_report.write_html(Path(tmp) / "html", summary, tables, robots, fits, comparisons)
        t3 = time.perf_counter()
    print(f"dataset {ds}: {res.n_frames} frames, {len(res.entities)} entities")
    print(f"{'read tables s':>14} {'rrd s':>7} {'rrd MB':>7} {'html s':>7} {'total s':>8}")
    print(f"{t1 - t0:>14.2f} {t2 - t1:>7.2f} {size:>7.1f} {t3 - t2:>7.2f} {t3 - t0:>8.2f}")
    print()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", default="10000,100000")
    ap.add_argument("--dataset", help="also time `handpipe report` stages on this dataset (e.g. a `make demo` output)")
    args = ap.parse_args()
    if args.dataset:
        bench_dataset(Path(args.dataset))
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
