"""End-to-end benchmark of partitioned commands: whole commands in fresh processes, peak RSS per process.

  glove-1M     handpipe ingest glove on one generated 1 M-frame GraspDB file (236 MB), local pool of 2,
               next to the plain script of issue 14 run the same way: pandas read_csv(sep=r"\\s+") + the
               23 angle columns written to Parquet (the ratio is the target: >= 2x)
  glove-10M    the same command on one 10 M-frame file (2.4 GB): peak RSS <= 1.5x that of glove-1M, < 1 GB;
               and `handpipe report --no-html` on both datasets (the glove table streamed and decimated to
               --max-glove-frames): its peak RSS at 10 M frames <= 1.5x that at 1 M
  cluster      10 M glove frames in 10 files + 6,000 RGB-D frames (ingest glove + ingest rgbd), the local
               pool (--jobs 2) against --scheduler local:2 (a Dask LocalCluster of 2 workers) in the same run:
               cluster overhead <= 10 %

Every command is started from a small monitor that samples the process tree (/proc) every 20 ms and reports
each process's own peak RSS (VmHWM): the coordinator, and the largest worker.

    .venv/bin/python bench/bench_e2e.py                  # everything: about 10 minutes on 2 idle cores, 35 at load 12
                                                         # (+5 minutes the first time, generating ~5 GB of inputs)
    .venv/bin/python bench/bench_e2e.py --cases glove-1M
Generated inputs are cached in --dir (default $TMPDIR/handpipe-bench-e2e); --clean removes them.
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
sys.path.insert(0, str(REPO / "bench"))
CASES = ("glove-1M", "glove-10M", "cluster")
LINE = 236   # bytes per GraspDB line


# ------------------------------------------------------------------ generator

def graspdb_file(path: Path, n: int, seed: int = 0, start: str = "2024-05-06T10:00:00") -> Path:
    """A fixed-width GraspDB14 file of ``n`` 100 Hz frames of smooth 22-sensor motion (cached by size)."""
    from handpipe.stages.glove import formats as F

    if path.exists() and path.stat().st_size == n * LINE:
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    amp, freq, phase = rng.uniform(0.2, 1.2, 23), rng.uniform(0.05, 0.5, 23), rng.uniform(0, 6.28, 23)
    tmp = path.with_name(f".{path.name}.part")
    step = 1_000_000
    for a in range(0, n, step):
        b = min(n, a + step)
        t = np.arange(a, b) * 0.01
        v = amp * np.sin(2 * np.pi * freq * t[:, None] + phase) + 0.01 * rng.normal(size=(b - a, 23))
        F.write_graspdb(tmp, v, t, start, append=a > 0)
    os.replace(tmp, path)
    return path


def glove_files(d: Path, n_files: int, n: int) -> Path:
    """``n_files`` recordings of ``n`` frames (subjects su01..): copies of one generated file."""
    src = graspdb_file(d / "one" / f"{n}.txt", n)
    out = d / f"{n_files}x{n}"
    out.mkdir(parents=True, exist_ok=True)
    for k in range(n_files):
        p = out / f"{k + 1:02d}_ex01-rad-{k + 1:03d}-grasp-su{k + 1:02d}.txt"
        if not p.exists() or p.stat().st_size != src.stat().st_size:
            shutil.copyfile(src, p)
    return out


def rgbd_session(d: Path, frames: int) -> Path:
    import bench_rgbd

    bench_rgbd._render(d / f"rgbd{frames}", 24, frames)
    return d / f"rgbd{frames}" / "rec"


# ------------------------------------------------------------------ measuring

def _tree(root: int) -> list[int]:
    kids: dict[int, list[int]] = {}
    for e in os.listdir("/proc"):
        if e.isdigit():
            try:
                with open(f"/proc/{e}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(e))
    out, todo = [], [root]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += kids.get(p, [])
    return out


def _hwm_kb(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


# The measured command is started by this small launcher, not by the bench itself: the kernel counts the RSS of
# the process a child was spawned from into the child's ru_maxrss (exec records the old address space's
# high-water mark, and subprocess spawns with vfork), so a bench process that has grown (rendering the RGB-D
# session: 320 MB) would show as every command's peak.  The launcher is a fresh ~10 MB interpreter; it times the
# command itself, so its own start-up is not in the numbers.
LAUNCH = r"""
import ctypes, json, os, resource, subprocess, sys, time
# a child subreaper: processes the command leaves behind (the fork server of a --scheduler local:N cluster,
# which forked the workers and reaped them) become this process's children, so their CPU is counted too
ctypes.CDLL(None).prctl(36, 1, 0, 0, 0)   # PR_SET_CHILD_SUBREAPER
t0 = time.perf_counter()
p = subprocess.Popen(sys.argv[1:])
_, status, ru = os.wait4(p.pid, 0)
wall = time.perf_counter() - t0
deadline = time.perf_counter() + 30
while time.perf_counter() < deadline:   # the orphans exit once the command has (their pipe to it closes)
    try:
        if os.wait4(-1, os.WNOHANG)[0] == 0:
            time.sleep(0.01)
    except ChildProcessError:
        break
ch = resource.getrusage(resource.RUSAGE_CHILDREN)
sys.stderr.write("\nBENCH_RUSAGE " + json.dumps({"wall_s": wall, "cpu_s": ch.ru_utime + ch.ru_stime,
                                                  "maxrss_kb": ch.ru_maxrss, "pid": p.pid}) + "\n")
sys.exit(os.waitstatus_to_exitcode(status))
"""


def run(argv: list[str], env: dict[str, str] | None = None, interval: float = 0.1) -> dict:
    """Run a command (through ``LAUNCH``); its wall time, CPU and peak RSS: of the largest process of its tree
    exactly (the launcher's ``RUSAGE_CHILDREN`` covers the command, every worker it reaped and, as a child
    subreaper, the processes left behind: a cluster's fork server and the workers it reaped), and per process
    (``VmHWM``, sampled every ``interval`` s, to tell the coordinator from the workers).  The sampler reads
    /proc in this process, on the same 2 cores as the command: every 20 ms it cost the 3-process handpipe
    command 0.05-0.1 s of its 1.6 s, so it samples every 0.1 s and the exact peak comes from the kernel."""
    p = subprocess.Popen([sys.executable, "-c", LAUNCH, *argv], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         env=env)
    peaks: dict[int, int] = {}
    while True:
        pid, status, _ = os.wait4(p.pid, os.WNOHANG)
        if pid:
            break
        for q in _tree(p.pid)[1:]:   # the launcher's command and its workers
            h = _hwm_kb(q)
            if h:
                peaks[q] = max(peaks.get(q, 0), h)
        time.sleep(interval)
    err = p.stderr.read().decode(errors="replace")
    rc = os.waitstatus_to_exitcode(status)
    lines = [ln for ln in err.splitlines() if ln.startswith("BENCH_RUSAGE ")]
    if rc or not lines:
        raise SystemExit(f"{' '.join(argv)} failed ({rc}): {err[-2000:]}")
    m = json.loads(lines[-1].split(" ", 1)[1])
    main_rss = peaks.get(m["pid"], 0)
    workers = [v for k, v in peaks.items() if k != m["pid"]]
    # CPU of the command and every worker it reaped (wait4): comparable on a busy machine, where wall time is not
    return {"wall_s": m["wall_s"], "cpu_s": m["cpu_s"], "rss_main_mb": main_rss / 1024,
            "rss_worker_mb": max(workers, default=0) / 1024, "rss_max_mb": m["maxrss_kb"] / 1024,
            "processes": max(1, len(peaks))}


def median_run(runs: list[dict]) -> dict:
    """The run of median wall time, with every run's wall and CPU beside it (``walls_s``, ``cpus_s``)."""
    ordered = sorted(runs, key=lambda r: r["wall_s"])
    r = dict(ordered[len(ordered) // 2])
    r.update({"walls_s": [x["wall_s"] for x in runs], "cpus_s": [x["cpu_s"] for x in runs],
              "rss_max_mb": max(x["rss_max_mb"] for x in runs)})
    return r


HP = str(Path(sys.executable).with_name("handpipe"))

PLAIN = """
import sys, pandas as pd
df = pd.read_csv(sys.argv[1], sep=r"\\s+", header=None)
df.iloc[:, 7:30].to_parquet(sys.argv[2])
"""


def _fmt(name: str, r: dict, frames: int | None = None) -> str:
    fps = frames / r["wall_s"] if frames else 0.0
    rate = (f"{fps / 1e6:6.2f} M frames/s" if fps >= 1e5 else f"{fps:8,.0f} frames/s") if frames else " " * 17
    return (f"  {name:<44} {r['wall_s']:7.2f} s wall {r['cpu_s']:7.2f} s CPU  {rate}  peak RSS: main {r['rss_main_mb']:6.0f} MB, "
            f"largest worker {r['rss_worker_mb']:6.0f} MB ({r['processes']} processes; largest exact {r['rss_max_mb']:.0f} MB)")


def glove_cmd(src: Path, out: Path, *extra: str) -> list[str]:
    shutil.rmtree(out, ignore_errors=True)
    return [HP, "-q", "ingest", "glove", str(src), "--out", str(out), *extra]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    ap.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()) / "handpipe-bench-e2e")
    ap.add_argument("--frames", type=int, default=1_000_000, help="frames of the small glove file (x10 for the large)")
    ap.add_argument("--rgbd-frames", type=int, default=6000)
    ap.add_argument("--repeat", type=int, default=3, help="runs of glove-1M (plain and handpipe alternating); medians")
    ap.add_argument("--cluster-repeat", type=int, default=2, help="rounds of the cluster case (the two modes alternating)")
    ap.add_argument("--clean", action="store_true")
    a = ap.parse_args()
    if a.clean:
        shutil.rmtree(a.dir, ignore_errors=True)
        return
    d = a.dir
    out = d / "out"
    print(f"load before: {os.getloadavg()[0]:.2f} (uptime 1-min average; 2 cores: > 0.5 means others are running)")
    res: dict[str, dict] = {}
    n = a.frames
    if "glove-1M" in a.cases or "glove-10M" in a.cases:
        one = graspdb_file(d / "one" / f"{n}.txt", n)
        # alternating, so a slow minute of the machine hits both; the ratio is of the median runs
        pr, hr = [], []
        for _ in range(a.repeat):
            pr.append(run([sys.executable, "-c", PLAIN, str(one), str(d / "plain.parquet")]))
            hr.append(run(glove_cmd(one, out / "g1", "--jobs", "2")))
        plain, hp = median_run(pr), median_run(hr)
        res["glove-1M"] = {"handpipe": hp, "plain": plain}
        if "glove-10M" in a.cases:
            res["report-1M"] = run([HP, "-q", "report", "--in", str(out / "g1"), "--no-html"])
        print(f"ingest glove, {n:,} frames in one file ({one.stat().st_size / 1e6:.0f} MB):")
        print(_fmt("plain pandas read_csv + to_parquet (23 columns)", plain, n))
        print(_fmt("handpipe ingest glove --jobs 2", hp, n))
        if a.repeat > 1:
            for name, r in (("plain", plain), ("handpipe", hp)):
                print(f"  {name} walls (s): {', '.join(f'{w:.2f}' for w in r['walls_s'])}")
        print(f"  -> handpipe / plain speed: {plain['wall_s'] / hp['wall_s']:.2f}x wall, {plain['cpu_s'] / hp['cpu_s']:.2f}x CPU "
              f"(medians of {a.repeat}; target >= 2x wall on 2 idle cores)")
    if "glove-10M" in a.cases:
        big = graspdb_file(d / "one" / f"{10 * n}.txt", 10 * n, seed=1)
        hp10 = run(glove_cmd(big, out / "g10", "--jobs", "2"))
        res["glove-10M"] = hp10
        small = res["glove-1M"]["handpipe"]
        peak = lambda r: r["rss_max_mb"]   # noqa: E731  (exact: wait4's ru_maxrss, the largest process)
        print(f"ingest glove, {10 * n:,} frames in one file ({big.stat().st_size / 1e9:.2f} GB):")
        print(_fmt("handpipe ingest glove --jobs 2", hp10, 10 * n))
        print(f"  -> largest process peak RSS 10x frames / 1x: {peak(hp10) / peak(small):.2f} (target <= 1.5, and < 1 GB: "
              f"{peak(hp10):.0f} MB)")
        rep10 = res["report-10M"] = run([HP, "-q", "report", "--in", str(out / "g10"), "--no-html"])
        rep1 = res["report-1M"]
        print("report --no-html (the Rerun recording; glove table streamed, decimated to --max-glove-frames):")
        print(_fmt(f"report, {n:,} glove frames", rep1, n))
        print(_fmt(f"report, {10 * n:,} glove frames", rep10, 10 * n))
        print(f"  -> report peak RSS 10x frames / 1x: {peak(rep10) / peak(rep1):.2f} (target <= 1.5)")
        shutil.rmtree(out / "g10", ignore_errors=True)
    if "cluster" in a.cases:
        gl = glove_files(d, 10, n)
        rg = rgbd_session(d, a.rgbd_frames)
        modes = (("local pool (--jobs 2)", ("--jobs", "2")), ("--scheduler local:2", ("--scheduler", "local:2")))
        # --cluster-repeat rounds, the order of the two alternating (AB BA ...), so a drift of the machine's speed hits both
        runs: dict[str, list[tuple[dict, dict]]] = {name: [] for name, _ in modes}
        for k in range(a.cluster_repeat):
            for name, extra in (modes if k % 2 == 0 else modes[::-1]):
                g = run(glove_cmd(gl, out / "c", *extra))
                r = run([HP, "-q", "ingest", "rgbd", str(rg), "--out", str(out / "c"), *extra])
                runs[name].append((g, r))
        print(f"10 x {n:,} glove frames + {a.rgbd_frames:,} RGB-D frames ({a.cluster_repeat} rounds, alternating):")
        for name, pairs in runs.items():
            for g, r in pairs:
                print(_fmt(f"ingest glove, {name}", g, 10 * n))
                print(_fmt(f"ingest rgbd, {name}", r, a.rgbd_frames))
        med = lambda xs: float(np.median(xs))   # noqa: E731
        tot = {k: med([g["wall_s"] + r["wall_s"] for g, r in v]) for k, v in runs.items()}
        cpu = {k: med([g["cpu_s"] + r["cpu_s"] for g, r in v]) for k, v in runs.items()}
        base, cl = tot["local pool (--jobs 2)"], tot["--scheduler local:2"]
        cb, cc = cpu["local pool (--jobs 2)"], cpu["--scheduler local:2"]
        print(f"  -> total (median of {a.cluster_repeat}) {base:.1f} s local pool, {cl:.1f} s LocalCluster: overhead "
              f"{100 * (cl / base - 1):+.1f} % wall, {100 * (cc / cb - 1):+.1f} % CPU (target <= 10 %)")
        rows = {k: v[-1] for k, v in runs.items()}
        res["cluster"] = {k: {"glove": g, "rgbd": r} for k, (g, r) in rows.items()}
        shutil.rmtree(out / "c", ignore_errors=True)
    print(f"load after: {os.getloadavg()[0]:.2f}")
    (d / "last.json").write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
