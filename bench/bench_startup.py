"""Start-up time of the `handpipe` CLI: help and shell completion must answer at once.

Standalone: `.venv/bin/python bench/bench_startup.py [--runs 10]`. Each case runs in a fresh process,
`--runs` times; the table gives the median and the fastest wall time next to `python -c "pass"` (the
interpreter's own floor) measured in the same run, and which heavy libraries each command imported
(from `python -X importtime`). Target: `handpipe --help` and `handpipe fit retarget --help` under 0.35 s.

Two commands that compute, on inputs too small to matter (generated into a temporary folder), give the fixed
cost every run of them pays: `ingest glove` of a 200-frame GraspDB file and `fit retarget` of 10 fingertip frames
onto the shipped DEXMART model, each through the entry point a user runs (``main()`` without an argv).
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HEAVY = ("pandas", "pyarrow", "open3d", "rerun", "matplotlib", "scipy", "sklearn", "cv2", "numpy")
TARGET_S = 0.35
ENTRY = "import sys; from handpipe.pipeline.cli import main; sys.exit(main(sys.argv[1:]))"
# the console script's own call: main() reads sys.argv (and, as the process's command, skips the final collection)
RUN = "import sys; from handpipe.pipeline.cli import main; sys.exit(main())"


def tiny_inputs(d: Path) -> dict[str, Path]:
    """A 200-frame GraspDB recording and 10 fingertip frames of DEXMART (its own FK at 10 postures)."""
    from datetime import datetime

    import numpy as np
    import pandas as pd

    from handpipe.stages.glove import formats as F
    from handpipe.stages.glove.layouts import load_layout
    from handpipe.stages.handmodel import load_hand

    lay = load_layout("cyberglove22")
    slots = np.zeros((200, 23))
    slots[:, lay.active_slots] = 0.2 * np.sin(np.linspace(0, 3, 200))[:, None]
    glove = d / "01_ex01-rad-001-grasp-su01.txt"
    F.write_graspdb(glove, slots, np.arange(200) * 0.01, datetime(2020, 1, 1))
    hand = load_hand("dexmart")
    q = np.linspace(hand.lower, hand.upper, 12)[1:-1]
    tips = hand.fingertips(q)
    df = pd.DataFrame({"subject": "s1", "sample": np.arange(len(q))})
    for j, f in enumerate(hand.fingers):
        for a, ax in enumerate("xyz"):
            df[f"{f}_tip_{ax}"] = tips[:, j, a]
    fingertips = d / "tips.parquet"
    df.to_parquet(fingertips)
    return {"glove": glove, "tips": fingertips, "out": d / "ds"}


def cases(tiny: dict[str, Path]) -> list[tuple[str, list[str], dict[str, str]]]:
    py = sys.executable
    comp = {"_HANDPIPE_COMPLETE": "complete_bash", "COMP_WORDS": "handpipe fit re", "COMP_CWORD": "2"}
    out = str(tiny["out"])
    return [
        ('python -c "pass"', [py, "-c", "pass"], {}),
        ("handpipe --help", [py, "-c", ENTRY, "--help"], {}),
        ("handpipe fit retarget --help", [py, "-c", ENTRY, "fit", "retarget", "--help"], {}),
        ("handpipe ingest glove --help", [py, "-c", ENTRY, "ingest", "glove", "--help"], {}),
        ("handpipe report --help", [py, "-c", ENTRY, "report", "--help"], {}),
        ("completion: handpipe fit re<TAB>", [py, "-c", ENTRY], comp),
        ("ingest glove, 200 frames", [py, "-c", RUN, "-q", "ingest", "glove", str(tiny["glove"]), "--out", out, "--force"], {}),
        ("fit retarget, 10 frames (dexmart)", [py, "-c", RUN, "-q", "fit", "retarget", "--fingertips", str(tiny["tips"]),
                                               "--robot", "dexmart", "--align", "none", "--no-scale", "--out", out, "--force"], {}),
    ]


def heavy_imports(cmd: list[str], env: dict[str, str]) -> list[str]:
    r = subprocess.run([cmd[0], "-X", "importtime", *cmd[1:]], capture_output=True, text=True, env={**os.environ, **env})
    top = set()
    for line in r.stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            name = line.rsplit("|", 1)[1].strip()
            top.add(name.split(".")[0])
    return sorted(top & set(HEAVY))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="handpipe-startup-"))
    try:
        return _run(args, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _run(args, tmp: Path) -> int:
    rows = []
    tiny = tiny_inputs(tmp)
    for name, cmd, env in cases(tiny):
        e = {**os.environ, **env}
        times = []
        for _ in range(args.runs):
            shutil.rmtree(tiny["out"], ignore_errors=True)   # a new dataset each time (not a merge into the last)
            t0 = time.perf_counter()
            r = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=e)
            times.append(time.perf_counter() - t0)
            if r.returncode not in (0,):
                print(f"{name}: exit {r.returncode}: {r.stderr.decode()[-300:]}", file=sys.stderr)
                return 1
        shutil.rmtree(tiny["out"], ignore_errors=True)
        rows.append((name, statistics.median(times), min(times), heavy_imports(cmd, env)))
    load = os.getloadavg()[0]
    print(f"start-up, {args.runs} fresh processes each (load average {load:.2f}, {os.cpu_count()} cores)")
    print(f"{'command':36s} {'median s':>9s} {'min s':>7s}  heavy imports")
    for name, med, lo, heavy in rows:
        print(f"{name:36s} {med:9.3f} {lo:7.3f}  {', '.join(heavy) or '-'}")
    ok = True
    for name, med, _, _heavy in rows:
        if name in ("handpipe --help", "handpipe fit retarget --help"):
            good = med < TARGET_S
            ok &= good
            print(f"{'PASS' if good else 'FAIL'}  {name}: median {med:.3f} s (target < {TARGET_S} s)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
