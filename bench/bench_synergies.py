"""Benchmark: synergies + joint ranking + SHM tables on 1M and 10M frames × 24 joints, streamed from Parquet.

Setup writes a synthetic joint-angle table (human24 column names, low-rank structure + noise,
10 subjects, trials of 1000 frames, 5 grasp families) with pyarrow, in row groups.  Each
measurement runs the real CLI in a fresh subprocess (``handpipe fit synergies --no-weights``,
``handpipe fit shm``) and reports wall time and that subprocess's peak RSS (getrusage of the child).

    .venv/bin/python bench/bench_synergies.py                 # 1M and 10M frames
    .venv/bin/python bench/bench_synergies.py --sizes 1000000 # just 1M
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
import pyarrow as pa
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from handpipe.schemas import GRASP_FAMILIES, HUMAN24_JOINTS  # noqa: E402

_RUN = r"""
import resource, subprocess, sys, time, json
t = time.perf_counter()
r = subprocess.run(sys.argv[1:], capture_output=True, text=True)
dt = time.perf_counter() - t
ru = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"rc": r.returncode, "s": dt, "cpu": ru.ru_utime + ru.ru_stime, "rss_kb": ru.ru_maxrss,
                  "err": r.stderr[-2000:], "out": r.stdout[-3000:]}))
"""


def make_table(path: Path, n: int, seed: int = 0, group: int = 500_000) -> None:
    rng = np.random.default_rng(seed)
    J = len(HUMAN24_JOINTS)
    W = rng.normal(size=(J, 5)) * 0.15
    mid = rng.uniform(0.1, 0.6, size=J)
    subjects = pa.array([f"S{i:02d}" for i in range(1, 11)])
    fams = pa.array(list(GRASP_FAMILIES))
    writer = None
    frames_per_trial = 1000
    for a in range(0, n, group):
        m = min(group, n - a)
        row = np.arange(a, a + m)
        trial = row // frames_per_trial
        subj = (trial // 100) % 10            # 100 trials per subject, then the next subject
        fam = trial % len(GRASP_FAMILIES)
        z = rng.normal(size=(m, 5)) * np.array([1.0, 0.6, 0.4, 0.25, 0.15])
        X = mid + z @ W.T + 0.01 * rng.normal(size=(m, J))
        cols = {
            "subject": pa.DictionaryArray.from_arrays(pa.array(subj.astype(np.int32)), subjects),
            "trial": pa.array((trial % 100).astype(np.int64)).cast(pa.string()),
            "frame": pa.array(row % frames_per_trial),
            "grasp": pa.DictionaryArray.from_arrays(pa.array(fam.astype(np.int32)), fams),
        }
        for j, name in enumerate(HUMAN24_JOINTS):
            cols[name] = pa.array(X[:, j])
        t = pa.table(cols)
        if writer is None:
            writer = pq.ParquetWriter(path, t.schema, compression="zstd")
        writer.write_table(t, row_group_size=group)
    writer.close()


def measure(cmd: list[str]) -> dict:
    r = subprocess.run([sys.executable, "-c", _RUN, *cmd], capture_output=True, text=True, check=True)
    res = json.loads(r.stdout)
    if res["rc"] != 0:
        raise SystemExit(f"command failed: {' '.join(cmd)}\n{res['err']}")
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000000,10000000", help="comma-separated frame counts")
    ap.add_argument("--workdir", default=None, help="where to write the synthetic tables (default: a temp dir, removed)")
    args = ap.parse_args()
    hp = str(Path(sys.executable).with_name("handpipe"))
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench_syn_"))
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    try:
        for n in (int(s) for s in args.sizes.split(",")):
            path = work / f"joints_{n}.parquet"
            t0 = time.perf_counter()
            if not path.exists():
                make_table(path, n)
            setup = time.perf_counter() - t0
            syn = measure([hp, "-q", "fit", "synergies", "--in", str(path), "--no-weights", "--out", str(work / f"syn_{n}")])
            shm = measure([hp, "-q", "fit", "shm", "--in", str(path), "--out", str(work / f"syn_{n}")])
            wts = measure([hp, "-q", "fit", "synergies", "--in", str(path), "--out", str(work / f"synw_{n}")])
            rows.append((n, setup, path.stat().st_size / 2**20, syn, shm, wts))
            print(f"{n:>10,d} frames  setup {setup:6.1f} s  parquet {path.stat().st_size / 2**20:7.0f} MiB  "
                  f"synergies {syn['s']:6.1f} s (cpu {syn['cpu']:6.1f} s) / {syn['rss_kb'] / 1024:6.0f} MiB  "
                  f"ranking+SHM {shm['s']:6.1f} s (cpu {shm['cpu']:6.1f} s) / {shm['rss_kb'] / 1024:6.0f} MiB  "
                  f"synergies+weights {wts['s']:6.1f} s (cpu {wts['cpu']:6.1f} s) / {wts['rss_kb'] / 1024:6.0f} MiB", flush=True)
        print()
        print("| frames × 24 joints | Parquet | fit synergies --no-weights: wall / CPU / peak RSS "
              "| fit shm (ranking + 32 SHMs, LOSO CV): wall / CPU / peak RSS | fit synergies with per-frame weights: wall / CPU / peak RSS |")
        print("|---:|---:|---:|---:|---:|")
        def cell(r):
            return f"{r['s']:.1f} s / {r['cpu']:.1f} s / {r['rss_kb'] / 1024:.0f} MiB"

        for n, _setup, mib, syn, shm, wts in rows:
            print(f"| {n:,d} | {mib:.0f} MiB | {cell(syn)} | {cell(shm)} | {cell(wts)} |")
        print(f"\nmachine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at the end; each command in a fresh "
              "process (times include Python start-up and imports; CPU = user + system of that process)")
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
