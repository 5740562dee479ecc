"""Benchmark: CyberGlove ingest of generated 22-sensor recordings (GraspDB14 text and raw serial capture).

Each case runs in a fresh subprocess that times only the work (not the Python start-up) and reports its
own peak RSS (``resource.getrusage(RUSAGE_SELF).ru_maxrss``).  Every case ends with the same
numbers: the 24-DoF human model joints (+ wrist) of every frame, via the default mapping.

  text        handpipe read_graspdb (vectorised fixed-width decoder, all frames in memory) + mapping
  text-stream handpipe iter_graspdb blocks + mapping, nothing kept (bounded memory)
  baseline    pandas.read_csv(sep=r"\\s+") + numpy column selection + mapping
  serial-decode  handpipe read_serial_capture: framed and validated uint8 records (the records/s target)
  serial      handpipe read_serial_capture + gain/offset calibration + mapping
  serial-stream  iter_serial blocks + calibration + mapping, nothing kept
  idle        imports only (the fixed RSS every case pays)

Targets (issue 2): text >= 1,000,000 frames/s and >= 2x baseline; serial >= 10,000,000 records/s;
streaming RSS of a 10M-frame file < 10x that of a 1M-frame file.

    .venv/bin/python bench/bench_glove.py                       # 1M and 10M frames
    .venv/bin/python bench/bench_glove.py --sizes 1000000       # just 1M
    .venv/bin/python bench/bench_glove.py --repeat 3            # best of 3
Generated files are cached in --dir (default $TMPDIR/handpipe-bench-glove); --clean removes them.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CASES = ("idle", "text", "text-stream", "baseline", "serial-decode", "serial", "serial-stream")


def _setup():
    from handpipe.stages.glove.calibration import GainOffsetCalibration
    from handpipe.stages.glove.layouts import load_layout
    from handpipe.stages.glove.mapping import load_mapping

    layout = load_layout("cyberglove22")
    mapping = load_mapping("default", layout)
    cal = GainOffsetCalibration(layout.sensors, np.full(22, 0.012), np.full(22, 120.0))
    return layout, mapping, cal


def generate(d: Path, n: int, seed: int = 0) -> tuple[Path, Path]:
    """A 22-sensor GraspDB14 text file and a serial capture of the same ``n`` frames (cached)."""
    from handpipe.stages.glove import formats as F

    d.mkdir(parents=True, exist_ok=True)
    text, ser = d / f"glove_{n}.txt", d / f"glove_{n}.raw"
    if text.exists() and ser.exists() and text.stat().st_size == n * 236 and ser.stat().st_size == n * 24:
        return text, ser
    layout, mapping, cal = _setup()
    rng = np.random.default_rng(seed)
    amp = rng.uniform(0.2, 1.2, 22)
    freq = rng.uniform(0.05, 0.5, 22)
    step = 1_000_000
    tmp_t, tmp_s = d / f".{text.name}.part", d / f".{ser.name}.part"
    with open(tmp_s, "wb") as fs:
        for a in range(0, n, step):
            b = min(n, a + step)
            t = np.arange(a, b) * 0.01                       # 100 Hz
            sens = amp * np.sin(2 * np.pi * freq * t[:, None]) + 0.01 * rng.normal(size=(b - a, 22))
            raw = np.clip(np.rint(cal.invert(sens)), 1, 255).astype(np.uint8)
            ang = cal.apply(raw)                             # the text file holds the same angles
            slots = np.zeros((b - a, 23))
            slots[:, layout.active_slots] = ang
            F.write_graspdb(tmp_t, slots, t, "2024-05-06T10:00:00", append=a > 0)
            rec = np.empty((b - a, 24), dtype=np.uint8)
            rec[:, 0], rec[:, 1:-1], rec[:, -1] = ord("G"), raw, 0
            fs.write(rec.tobytes())
    os.replace(tmp_t, text)
    os.replace(tmp_s, ser)
    return text, ser


def child(case: str, path: str) -> dict:
    import resource

    import pandas as pd

    from handpipe.stages.glove import formats as F

    layout, mapping, cal = _setup()
    slots = layout.active_slots
    hp = F.avoid_hugepage_stalls()   # as the CLI does; applies to every case, the baseline too
    t0, c0 = time.perf_counter(), time.process_time()
    frames, check = 0, 0.0
    if case == "text":
        rec = F.read_graspdb(path)
        j = mapping.apply(rec.values, columns=slots)
        frames, check = len(j), float(j[-1].sum())
    elif case == "text-stream":
        for ch in F.iter_graspdb(path, reuse=True):
            j = mapping.apply(ch.values, columns=slots)
            frames += len(j)
            check = float(j[-1].sum())
    elif case == "baseline":
        df = pd.read_csv(path, sep=r"\s+", header=None)
        v = df.to_numpy(dtype=np.float64)[:, 7:]
        j = mapping.apply(v, columns=slots)
        frames, check = len(j), float(j[-1].sum())
    elif case == "serial-decode":
        rec = F.read_serial_capture(path, 22)   # framed, validated uint8 records
        frames, check = rec.n, float(rec.values[-1].sum())
    elif case == "serial":
        rec = F.read_serial_capture(path, 22)
        j = mapping.apply(cal.apply(rec.values))
        frames, check = len(j), float(j[-1].sum())
    elif case == "serial-stream":
        for raw, _, _, _ in F.iter_serial(path, 22):
            if len(raw):
                j = mapping.apply(cal.apply(raw))
                frames += len(j)
                check = float(j[-1].sum())
    elif case != "idle":
        raise SystemExit(f"unknown case {case}")
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"case": case, "s": dt, "cpu": cpu, "frames": frames, "check": check, "rss_mb": _peak_rss_mb(resource),
            "hugepage_madvise_off": hp}


def _peak_rss_mb(resource) -> float:
    """Peak RSS of this process image: VmHWM (getrusage's ru_maxrss survives exec on Linux, so it would
    report the parent's peak when that was larger)."""
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_case(case: str, path: Path, repeat: int) -> dict:
    best = None
    for _ in range(repeat):
        r = subprocess.run([sys.executable, __file__, "--child", case, str(path)], capture_output=True, text=True)
        if r.returncode:
            raise SystemExit(f"{case} failed:\n{r.stderr[-3000:]}")
        out = json.loads(r.stdout.strip().splitlines()[-1])
        if best is None or out["s"] < best["s"]:
            best = out
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1000000,10000000", help="comma-separated frame counts")
    ap.add_argument("--repeat", type=int, default=1, help="runs per case; the fastest is reported")
    ap.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()) / "handpipe-bench-glove")
    ap.add_argument("--clean", action="store_true", help="delete the generated files afterwards")
    ap.add_argument("--child", nargs=2, metavar=("CASE", "PATH"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(*a.child)))
        return
    sizes = [int(s) for s in a.sizes.split(",")]
    print(f"# glove ingest benchmark, {os.cpu_count()} CPUs, python {sys.version.split()[0]}, load average {os.getloadavg()[0]:.2f}")
    rows = []
    for n in sizes:
        t0 = time.perf_counter()
        text, ser = generate(a.dir, n)
        print(f"# {n:,} frames: {text.stat().st_size / 1e6:.0f} MB text, {ser.stat().st_size / 1e6:.0f} MB serial "
              f"(generated/cached in {time.perf_counter() - t0:.1f} s)", flush=True)
        cases = ["idle", "text", "text-stream", "serial-decode", "serial", "serial-stream"] + (["baseline"] if n <= 2_000_000 else [])
        if n > 2_000_000:   # materialising 10M frames is not the streaming claim; keep the bench short
            cases = [c for c in cases if c not in ("text", "serial")]
        for c in cases:
            r = run_case(c, ser if c.startswith("serial") else text, a.repeat)
            r["n"] = n
            rows.append(r)
            if c != "idle" and r["frames"] != n:
                raise SystemExit(f"{c}: read {r['frames']} frames, expected {n}")
    print(f"{'case':<15}{'frames':>12}{'wall s':>9}{'cpu s':>9}{'frames/s':>14}{'frames/cpu-s':>14}{'peak RSS MB':>13}")
    for r in rows:
        fps = r["frames"] / r["s"] if r["frames"] else float("nan")
        fpc = r["frames"] / r["cpu"] if r["frames"] and r["cpu"] else float("nan")
        print(f"{r['case']:<15}{r['n']:>12,}{r['s']:>9.3f}{r['cpu']:>9.3f}{fps:>14,.0f}{fpc:>14,.0f}{r['rss_mb']:>13.0f}")
    print(f"# load average now {os.getloadavg()[0]:.2f}: on a shared machine wall-clock rates drop, frames per CPU-second less so")
    # targets
    by = {(r["case"], r["n"]): r for r in rows}
    n1 = min(sizes)
    def fps(c, n):
        return by[(c, n)]["frames"] / by[(c, n)]["s"]
    checks = []
    if ("text", n1) in by and ("baseline", n1) in by:
        checks.append((f"text >= 1,000,000 frames/s ({fps('text', n1):,.0f})", fps("text", n1) >= 1e6))
        checks.append((f"text >= 2x baseline ({fps('text', n1) / fps('baseline', n1):.1f}x)", fps("text", n1) >= 2 * fps("baseline", n1)))
    if ("serial-decode", n1) in by:
        checks.append((f"serial decode >= 10,000,000 records/s ({fps('serial-decode', n1):,.0f})", fps("serial-decode", n1) >= 1e7))
    big = max(sizes)
    if big >= 10 * n1:
        for c in ("text-stream", "serial-stream"):
            ratio = by[(c, big)]["rss_mb"] / by[(c, n1)]["rss_mb"]
            checks.append((f"{c} RSS {big:,} / {n1:,} frames = {ratio:.2f} (< 10)", ratio < 10))
    for msg, ok in checks:
        print(f"{'PASS' if ok else 'FAIL'}  {msg}")
    if a.clean:
        shutil.rmtree(a.dir, ignore_errors=True)


if __name__ == "__main__":
    main()
