"""Benchmark: RGB-D ingest on 640 × 480 rendered frames (hand with fingertip + panel markers, Kinect-like noise).

Two figures (issue 5), each with the peak RSS of the processes that did the work:

  decode-only   OpenCV decoding of the same colour + 16-bit depth PNGs, on all cores (one process per core,
                single-threaded OpenCV) — the issue's reference for the physical limit of ingest from files;
                and, for comparison, the same with handpipe's own decoder (``stages/rgbd/png.py``: ISA-L
                inflate + numpy unfiltering), which ingest uses — what is left above it is detection,
                palm fits, tables and writes;
  ingest        ``handpipe ingest rgbd`` of the same files on all cores (``--jobs`` = cores), decode included:
                stage time from the manifest (input hashing + decode + detection + palm fits + tables +
                Parquet writes) and the wall time of the whole command (Python start-up and imports too);
  detect        detection + deprojection + panel identification (one process, one core) on frames already
                decoded in memory, then the batched camera → hand palm fits of all of them.

Targets: ingest ≥ 80 % of the decode-only rate; detect ≥ 300 frames/s per core.  Decode-only and
ingest alternate for --rounds rounds and the best of each is reported (the machine may be shared).

    .venv/bin/python bench/bench_rgbd.py                # 32 distinct frames, 1536 files (51 s at 30 Hz)
    .venv/bin/python bench/bench_rgbd.py --frames 384   # fewer files (start-up weighs more in the whole command)
    .venv/bin/python bench/bench_rgbd.py --accuracy 60 4   # accuracy on 4 open-hand + 60 grasp frames
Frames are rendered once into --dir (default $TMPDIR/handpipe-bench-rgbd); --clean removes them.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))


def _render(folder: Path, distinct: int, total: int) -> None:
    """``distinct`` rendered frames (open hand first), copied round-robin up to ``total`` files."""
    import pandas as pd

    import rgbd_synth as rs

    if (folder / "rec" / "frames.csv").exists() and len(pd.read_csv(folder / "rec" / "frames.csv")) == total:
        return
    shutil.rmtree(folder, ignore_errors=True)
    src = folder / "src"
    rs.make_session(src, distinct - 1, seed=11)
    rec = folder / "rec"
    (rec / "color").mkdir(parents=True)
    (rec / "depth").mkdir(parents=True)
    rows = ["frame,t,color,depth,subject,trial,open_hand"]
    for i in range(total):
        j = i % distinct
        for kind in ("color", "depth"):
            shutil.copyfile(src / kind / f"{j:06d}.png", rec / kind / f"{i:06d}.png")
        rows.append(f"{i},{i / 30:.6f},color/{i:06d}.png,depth/{i:06d}.png,S2,bench,{int(i == 0)}")
    (rec / "frames.csv").write_text("\n".join(rows) + "\n")
    shutil.copyfile(src / "intrinsics.json", rec / "intrinsics.json")


def _decode_part(paths: list[tuple[str, str]], decoder: str = "opencv") -> tuple[float, int]:
    import cv2
    cv2.setNumThreads(1)
    from handpipe.stages.rgbd.frames import read_pair
    t0, c0 = time.perf_counter(), time.process_time()
    for c, d in paths:
        if decoder == "opencv":
            a = cv2.imread(c, cv2.IMREAD_UNCHANGED)
            b = cv2.imread(d, cv2.IMREAD_UNCHANGED)
        else:  # what ingest's workers call
            a, b = read_pair(c, d, channel_order="rgb")
        assert a is not None and b is not None
    return time.perf_counter() - t0, _peak_rss_kb(), time.process_time() - c0


def _peak_rss_kb() -> int:
    """This process's own peak RSS: VmHWM belongs to the address space, so it starts afresh at exec
    (ru_maxrss does not: a child started by vfork + exec inherits the parent's peak)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


# runs the command and prints the rusage of it and the workers it reaped; started from this small
# process, the command's ru_maxrss cannot inherit the benchmark's own peak (vfork shares its memory)
_WRAP = ("import json, os, subprocess, sys, time; t = time.perf_counter(); "
         "p = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE); "
         "err = p.stderr.read(); _, st, ru = os.wait4(p.pid, 0); "
         "print(json.dumps({'rc': os.waitstatus_to_exitcode(st), 'wall': time.perf_counter() - t, 'maxrss_kb': ru.ru_maxrss, "
         "'cpu': ru.ru_utime + ru.ru_stime, 'stderr': err.decode(errors='replace')}))")


def decode_only(rec: Path, cores: int, decoder: str = "opencv") -> dict:
    import pandas as pd
    df = pd.read_csv(rec / "frames.csv")
    pairs = [(str(rec / c), str(rec / d)) for c, d in zip(df["color"], df["depth"])]
    _decode_part(pairs[: min(16, len(pairs))], decoder)  # warm the page cache like the ingest run will find it
    parts = [pairs[k::cores] for k in range(cores)]
    t0 = time.perf_counter()
    # spawned, not forked: a forked child's RSS would include this process's pages (rendered frames)
    with ProcessPoolExecutor(cores, mp_context=multiprocessing.get_context("spawn")) as ex:
        res = list(ex.map(_decode_part, parts, [decoder] * cores))
    wall = time.perf_counter() - t0
    busy = max(r[0] for r in res)
    return {"pairs": len(pairs), "rate": len(pairs) / busy, "rate_wall": len(pairs) / wall,
            "cpu_ms": sum(r[2] for r in res) / len(pairs) * 1e3,
            "per_core": len(pairs) / sum(r[0] for r in res), "rss_mb": max(r[1] for r in res) / 1024}


def ingest(rec: Path, out: Path, cores: int) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    exe = Path(sys.executable).with_name("handpipe")
    cmd = [str(exe), "-q", "ingest", "rgbd", str(rec), "--out", str(out), "--jobs", str(cores)]

    def run(argv):
        r = json.loads(subprocess.run([sys.executable, "-c", _WRAP, *argv], capture_output=True, text=True, check=True).stdout)
        if r["rc"] != 0:
            raise SystemExit(f"{' '.join(argv)} failed: {r['stderr']}")
        return r
    fixed = run([str(exe), "ingest", "rgbd", "--help"])["cpu"]  # CPU of the fixed part (start-up, imports)
    r = run(cmd)
    run_ = json.loads((out / "manifest.json").read_text())["runs"][-1]
    n = run_["summary"]["frames"]
    return {"frames": n, "stage_s": run_["timings_s"]["compute"], "wall_s": r["wall"], "cpu_ms": (r["cpu"] - fixed) / n * 1e3,
            "rate": n / run_["timings_s"]["compute"], "rate_wall": n / r["wall"], "rss_mb": r["maxrss_kb"] / 1024,
            "summary": run_["summary"]}


def detect_only(rec: Path, n_frames: int, repeat: int) -> dict:
    import cv2
    cv2.setNumThreads(1)
    import pandas as pd

    from handpipe.stages.rgbd.detect import OK, MarkerDetector
    from handpipe.stages.rgbd.frames import read_pair
    from handpipe.stages.rgbd.intrinsics import load_intrinsics
    from handpipe.stages.rgbd.markers import load_markers
    from handpipe.stages.rgbd.palm import fit_palm

    cfg = load_markers()
    intr = load_intrinsics(rec / "intrinsics.json")
    df = pd.read_csv(rec / "frames.csv").head(n_frames)
    frames = [read_pair(rec / c, rec / d) for c, d in zip(df["color"], df["depth"])]
    det = MarkerDetector(cfg, intr, 1000.0)
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        results = [det.detect(b, d) for b, d in frames]
        # the batched camera → hand fit of every frame (what build_tables does per dataset)
        pidx = [cfg.labels.index(p) for p in cfg.panel_labels]
        pan = np.stack([np.where((r.status[pidx] == OK)[:, None], r.xyz[pidx], np.nan) for r in results])
        w = np.stack([r.conf[pidx] for r in results])
        fit_palm(pan, cfg.panel_points(), w, "rigid")
        best = min(best, time.perf_counter() - t0)
    return {"frames": len(frames), "rate": len(frames) / best, "ms": best / len(frames) * 1e3,
            "rss_mb": _peak_rss_kb() / 1024}


def accuracy(folder: Path, n_grasps: int, n_open: int) -> None:
    """Fingertip / palm / finger-length errors of ingest on a rendered session with known truth (as the tests)."""
    import pandas as pd

    import rgbd_synth as rs
    from conftest import run_cli
    from handpipe.schemas import FINGERS
    from handpipe.stages.rgbd.palm import quaternion_to_rotation, rotation_angle

    shutil.rmtree(folder, ignore_errors=True)
    truth = rs.make_session(folder / "rec" / "S2_t1", n_grasps, seed=1, n_open=n_open)
    tru = np.stack([t.tips_hand for t in truth])
    R_true = np.stack([np.linalg.inv(t.T_cam_hand)[:3, :3] for t in truth])
    print(f"accuracy: 640x480, hand at 0.5 m, Kinect-like noise, {n_open} open-hand + {n_grasps} random grasps")
    for fit in ("rigid", "affine"):
        ds = folder / f"ds_{fit}"
        code, _, err = run_cli("-q", "ingest", "rgbd", str(folder / "rec"), "--out", str(ds), "--fit", fit)
        assert code == 0, err
        ft = pd.read_parquet(ds / "fingertips").sort_values("frame")
        est = np.stack([ft[[f"{f}_tip_{a}" for a in "xyz"]].to_numpy() for f in FINGERS], 1)
        e = np.linalg.norm(est - tru, axis=-1) * 1000
        ok = np.isfinite(e)
        pp = pd.read_parquet(ds / "palm_pose").sort_values("frame")
        ang = np.degrees(rotation_angle(quaternion_to_rotation(pp[["qw", "qx", "qy", "qz"]].to_numpy()), R_true))
        sj = pd.read_parquet(ds / "subjects" / "subjects.parquet")
        le = max(abs(sj[f"{f}_length_m"].iloc[0] - rs.LENGTHS[f]) for f in FINGERS) * 1000
        print(f"  {fit:<6} fingertips (hand frame): reported {ok.mean():.0%}, error median {np.median(e[ok]):.2f} mm, "
              f"p95 {np.percentile(e[ok], 95):.2f} mm, max {e[ok].max():.2f} mm; palm rotation median {np.median(ang):.2f}°, "
              f"p90 {np.percentile(ang, 90):.2f}°, max {ang.max():.2f}°; finger lengths max error {le:.2f} mm")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=1536, help="frame files for the decode/ingest figures")
    ap.add_argument("--distinct", type=int, default=32, help="distinct rendered frames")
    ap.add_argument("--repeat", type=int, default=5, help="detect: best of N passes")
    ap.add_argument("--rounds", type=int, default=3, help="decode-only / ingest: best of N alternating rounds")
    ap.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()) / "handpipe-bench-rgbd")
    ap.add_argument("--clean", action="store_true")
    ap.add_argument("--accuracy", type=int, nargs=2, metavar=("GRASPS", "OPEN"),
                    help="instead: accuracy on a rendered session of GRASPS grasps after OPEN open-hand frames")
    a = ap.parse_args()
    if a.accuracy:
        accuracy(a.dir / "accuracy", *a.accuracy)
        return
    if a.clean:
        shutil.rmtree(a.dir, ignore_errors=True)
        return
    cores = os.cpu_count() or 1
    t0 = time.perf_counter()
    _render(a.dir, a.distinct, a.frames)
    print(f"frames: {a.frames} files of 640x480 ({a.distinct} distinct renders) in {a.dir} "
          f"(prepared in {time.perf_counter() - t0:.1f} s); cores: {cores}")
    rec = a.dir / "rec"
    # decode-only and ingest alternate, best of --rounds each: on a shared machine the load of
    # other processes changes from second to second, and the best run is the closest to the capacity
    dec = own = ing = None
    def best(old, new):
        return new if old is None or new["rate"] > old["rate"] else dict(old, cpu_ms=min(old["cpu_ms"], new["cpu_ms"]))
    for _ in range(a.rounds):
        d = decode_only(rec, cores)
        o = decode_only(rec, cores, "handpipe")
        g = ingest(rec, a.dir / "ds", cores)
        dec, own, ing = best(dec, d), best(own, o), best(ing, g)
        print(f"  round: decode-only OpenCV {d['rate']:.1f} pairs/s ({d['cpu_ms']:.1f} CPU ms/pair), handpipe's decoder "
              f"{o['rate']:.1f} ({o['cpu_ms']:.1f}), ingest {g['rate']:.1f} frames/s (stage; {g['cpu_ms']:.1f} CPU ms/frame), "
              f"whole command {g['rate_wall']:.1f}, load {os.getloadavg()[0]:.1f}")
    # in a fresh process: its peak RSS is then the detection's, not this process's rendering
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as ex:
        det = ex.submit(detect_only, rec, a.distinct, a.repeat).result()
    print(f"{'case':<34}{'frames/s':>10}{'per core':>10}{'peak RSS MB':>13}")
    print(f"{'decode-only (OpenCV, all cores)':<34}{dec['rate']:>10.1f}{dec['rate'] / cores:>10.1f}{dec['rss_mb']:>13.0f}")
    print(f"{'decode-only (handpipe decoder)':<34}{own['rate']:>10.1f}{own['rate'] / cores:>10.1f}{own['rss_mb']:>13.0f}")
    print(f"{'ingest rgbd, stage time':<34}{ing['rate']:>10.1f}{ing['rate'] / cores:>10.1f}{ing['rss_mb']:>13.0f}")
    print(f"{'ingest rgbd, whole command':<34}{ing['rate_wall']:>10.1f}{ing['rate_wall'] / cores:>10.1f}{ing['rss_mb']:>13.0f}")
    print(f"{'detect+deproject+palm (decoded)':<34}{det['rate']:>10.1f}{det['rate']:>10.1f}{det['rss_mb']:>13.0f}")
    ratio = ing["rate"] / dec["rate"]
    print(f"ingest / decode-only (OpenCV) = {ratio:.0%} (target >= 80%); whole command incl. start-up "
          f"{ing['rate_wall'] / dec['rate']:.0%}; against handpipe's own decoder {ing['rate'] / own['rate']:.0%}")
    print(f"CPU per frame (all processes, start-up excluded): decode-only OpenCV {dec['cpu_ms']:.1f} ms, handpipe's decoder "
          f"{own['cpu_ms']:.1f} ms, ingest {ing['cpu_ms']:.1f} ms -> ingest can reach {dec['cpu_ms'] / ing['cpu_ms']:.0%} "
          f"of the OpenCV decode-only rate on the same cores")
    print(f"detect = {det['ms']:.2f} ms/frame = {det['rate']:.0f} frames/s per core (target >= 300)")
    s = ing["summary"]
    print(f"ingest summary: fingertips {s['fingertips_valid']}/{s['fingertips_total']}, palm pose {s['palm_pose_ok']}/{s['frames']}")


if __name__ == "__main__":
    main()
