"""Fault injection with real processes: SIGKILL at every commit point, Ctrl-C / SIGTERM, disk errors, concurrent writers.

Every writing command commits through pipeline/snapshot.py, which passes numbered commit points; the
environment variable HANDPIPE_FAULT=kill:N makes the process SIGKILL itself at point N (oserror:N raises
ENOSPC there, sleep:N sleeps). After each kill the dataset must read as exactly the old or the new snapshot,
the next command must clean up and give the same result as an uninterrupted run.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from handpipe.pipeline import io, snapshot

REPO = Path(__file__).resolve().parents[1]
GLOVE_SRC = REPO / "sample_data" / "glove" / "graspdb"
RGBD_SRC = REPO / "sample_data" / "rgbd"
KILL_POINTS = sorted(snapshot.POINTS)
TABLES = {"ingest glove": ["glove", "glove_sensors", "quarantine/glove.parquet"],
          "ingest rgbd": ["frames", "markers", "palm_pose", "fingertips", "subjects/subjects.parquet", "quarantine/rgbd.parquet"]}
STATS = {"kills": 0, "whole": 0}


def _default_sigint() -> None:
    # a test run started in the background (`make test &`) ignores SIGINT, and an ignored signal stays ignored in
    # every process it starts: the writers these tests interrupt start with Ctrl-C's default action, as in a terminal
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def hp(*args: str, env: dict | None = None, **kw) -> subprocess.Popen:
    e = dict(os.environ, COLUMNS="200")
    e.pop(snapshot.FAULT_ENV, None)
    e.update(env or {})
    return subprocess.Popen([sys.executable, "-m", "handpipe.pipeline", "-q", *args], env=e, preexec_fn=_default_sigint,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def hp_run(*args: str, env: dict | None = None, timeout: float = 120) -> tuple[int, str, str]:
    p = hp(*args, env=env)
    out, err = p.communicate(timeout=timeout)
    return p.returncode, out, err


def _glove_inputs(root: Path) -> tuple[Path, Path]:
    a, b = root / "A", root / "B"
    for d, su in ((a, "su01"), (b, "su03")):
        d.mkdir(parents=True)
        for f in GLOVE_SRC.glob(f"01_ex01-rad-001-grasp-{su}*"):
            shutil.copy(f, d / f.name)
    return a, b


RGBD_FRAMES = 4   # the open hand and three grasps per recording: every table has rows, each ingest is quick


def _rgbd_inputs(root: Path) -> tuple[Path, Path]:
    out = []
    for d, su in ((root / "A" / "su01", "su01"), (root / "B" / "su02", "su02")):
        src = RGBD_SRC / su
        shutil.copytree(src, d, ignore=shutil.ignore_patterns("*.png"))
        lines = (src / "frames.csv").read_text().splitlines()[:RGBD_FRAMES + 1]
        (d / "frames.csv").write_text("\n".join(lines) + "\n")
        for row in lines[1:]:
            for rel in row.split(",")[2:4]:
                shutil.copy(src / rel, d / rel)
        out.append(d)
    return out[0], out[1]


def state(ds: Path, rels: list[str]) -> dict:
    """What a reader sees: per table the sorted recordings; checked against the manifest of the same snapshot."""
    snapshot.release_all_pins()
    m = json.loads((ds / "manifest.json").read_text())
    seen = {}
    for rel in rels:
        rec = m["entries"].get(rel)
        if rec is None:
            assert not io.table_exists(ds / rel), f"{rel} readable but not in the manifest"
            seen[rel] = None
            continue
        df = io.read_table(ds / rel)
        assert len(df) == rec["rows"], f"{rel}: {len(df)} rows read, manifest says {rec['rows']}"
        assert io.table_fingerprint(ds / rel) == rec["sha256"], f"{rel}: content differs from the manifest's hash"
        key = "trial" if "trial" in df.columns else ("subject" if "subject" in df.columns else "source")
        seen[rel] = sorted(map(str, df[key].unique()))
    # plain pandas agrees for a partitioned table
    first = rels[0]
    if seen[first] is not None:
        assert len(pd.read_parquet(ds / first)) == m["entries"][first]["rows"]
    snapshot.release_all_pins()
    return {"snapshot": m["snapshot"], "runs": len(m["runs"]), "tables": seen,
            "hashes": {rel: (m["entries"].get(rel) or {}).get("sha256") for rel in rels}}


@pytest.fixture(scope="module")
def glove_case(tmp_path_factory, run_cli):
    root = tmp_path_factory.mktemp("glove")
    a, b = _glove_inputs(root)
    base = root / "base"
    assert run_cli("-q", "ingest", "glove", str(a), "--out", str(base))[0] == 0
    ref = root / "ref"
    shutil.copytree(base, ref, symlinks=True)
    assert run_cli("-q", "ingest", "glove", str(b), "--out", str(ref))[0] == 0
    rels = TABLES["ingest glove"]
    return {"root": root, "base": base, "args": ["ingest", "glove", str(b)], "rels": rels, "cli": run_cli,
            "old": state(base, rels), "new": state(ref, rels)}


@pytest.fixture(scope="module")
def rgbd_case(tmp_path_factory, run_cli):
    root = tmp_path_factory.mktemp("rgbd")
    a, b = _rgbd_inputs(root)
    base = root / "base"
    assert run_cli("-q", "ingest", "rgbd", str(a), "--out", str(base), "--jobs", "1")[0] == 0
    ref = root / "ref"
    shutil.copytree(base, ref, symlinks=True)
    assert run_cli("-q", "ingest", "rgbd", str(b), "--out", str(ref), "--jobs", "1")[0] == 0
    rels = TABLES["ingest rgbd"]
    return {"root": root, "base": base, "args": ["ingest", "rgbd", str(b), "--jobs", "1"], "rels": rels, "cli": run_cli,
            "old": state(base, rels), "new": state(ref, rels)}


def _writer_in_commit_window(case: dict, ds: Path) -> subprocess.Popen:
    """A writer of ``case`` into ``ds`` that holds the lock and has staged its tables, sleeping before the commit."""
    p = hp(*case["args"], "--out", str(ds), env={snapshot.FAULT_ENV: "sleep:1", "HANDPIPE_FAULT_SLEEP": "60"})
    staging = snapshot.meta_dir(ds) / "staging"
    deadline = time.monotonic() + 60
    while not (staging.is_dir() and any(staging.iterdir())) and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.05)
    assert p.poll() is None, p.communicate()
    return p


def _kill_and_check(case: dict, point: int, tmp_path: Path, extra: list[str] = ()) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(case["base"], ds, symlinks=True)
    args = [*case["args"], "--out", str(ds), *extra]
    code, out, err = hp_run(*args, env={snapshot.FAULT_ENV: f"kill:{point}"})
    STATS["kills"] += 1
    assert code == -signal.SIGKILL, (code, err)
    seen = state(ds, case["rels"])
    want = case["old"] if point < 6 else case["new"]
    assert seen["tables"] == want["tables"], f"kill at point {point} ({snapshot.POINTS[point]}): not one whole snapshot"
    assert seen["runs"] == want["runs"]
    STATS["whole"] += 1
    # the next command cleans up and ends where an uninterrupted run ends
    code, out, err = case["cli"]("-q", *args)
    assert code == 0, err
    assert state(ds, case["rels"])["tables"] == case["new"]["tables"]
    assert snapshot.leftovers(ds) == [], snapshot.leftovers(ds)


@pytest.mark.parametrize("point", KILL_POINTS)
def test_kill_ingest_glove_at_every_commit_point(glove_case, point, tmp_path):
    _kill_and_check(glove_case, point, tmp_path)


@pytest.mark.parametrize("point", KILL_POINTS)
def test_kill_ingest_rgbd_at_every_commit_point(rgbd_case, point, tmp_path):
    _kill_and_check(rgbd_case, point, tmp_path)


FITS = {"synergies": (["fit", "synergies", "--no-weights"], "synergies/glove/synergies.parquet"),
        "shm": (["fit", "shm"], "synergies/glove/shm.parquet")}


@pytest.mark.parametrize("fit,point", [("synergies", 4), ("synergies", 6), ("shm", 3), ("shm", 6)])
def test_kill_fit_at_commit_points(glove_case, fit, point, tmp_path, run_cli):
    ds = tmp_path / "ds"
    shutil.copytree(glove_case["base"], ds, symlinks=True)
    cmd, table = FITS[fit]
    args = [*cmd, "--in", str(ds)]
    code, _, err = hp_run(*args, env={snapshot.FAULT_ENV: f"kill:{point}"})
    STATS["kills"] += 1
    assert code == -signal.SIGKILL, err
    snapshot.release_all_pins()
    m = json.loads((ds / "manifest.json").read_text())
    fitted = table in m["entries"]
    assert fitted == (point >= 6) and all(os.path.exists(ds / r) for r in m["entries"])
    assert os.path.exists(ds / table) == fitted   # the link shows the table exactly when the snapshot has it
    assert state(ds, glove_case["rels"])["tables"] == glove_case["old"]["tables"]
    STATS["whole"] += 1
    assert run_cli("-q", *args)[0] == 0
    assert snapshot.leftovers(ds) == [] and io.table_exists(ds / table)


def test_repair_after_a_kill(glove_case, tmp_path, run_cli):
    ds = tmp_path / "ds"
    shutil.copytree(glove_case["base"], ds, symlinks=True)
    code, _, _ = hp_run(*glove_case["args"], "--out", str(ds), env={snapshot.FAULT_ENV: "kill:4"})
    assert code == -signal.SIGKILL
    STATS["kills"] += 1
    code, out, err = run_cli("dataset", "check", str(ds))
    assert code == 1 and "leftover" in out and "--repair" in err
    code, out, err = run_cli("dataset", "check", str(ds), "--repair")
    assert code == 0, err
    assert out.strip().endswith("ok") and snapshot.leftovers(ds) == []
    assert state(ds, glove_case["rels"])["tables"] == glove_case["old"]["tables"]
    STATS["whole"] += 1


def test_deep_check_rehashes_every_part(glove_case, tmp_path, run_cli):
    """`dataset check --deep` recomputes each file's digest by the algorithm its manifest records: XXH3-128 for
    parts handpipe writes now, sha256 for an older dataset's bare digests; a changed byte is named."""
    import hashlib

    ds = tmp_path / "ds"
    shutil.copytree(glove_case["base"], ds, symlinks=True)
    n = snapshot.current_id(ds)
    mpath = snapshot.snapshot_dir(ds, n) / snapshot.MANIFEST
    m = json.loads(mpath.read_text())
    rec = m["entries"]["glove"]
    assert rec["files"] and all(d.startswith("xxh3-128:") for d in rec["files"].values())
    assert rec["sha256"] == io.table_fingerprint(ds / "glove")
    code, out, err = run_cli("dataset", "check", str(ds), "--deep")
    assert code == 0, err
    obj = snapshot.meta_dir(ds) / "objects" / rec["object"] / "glove"
    # an older dataset: bare sha256 digests, checked as sha256
    rec["files"] = {f: hashlib.sha256((obj / f).read_bytes()).hexdigest() for f in rec["files"]}
    rec["sha256"] = snapshot.entry_hash(rec["files"])
    mpath.write_text(json.dumps(m))
    code, out, err = run_cli("dataset", "check", str(ds), "--deep")
    assert code == 0, err
    victim = sorted(rec["files"])[0]
    b = bytearray((obj / victim).read_bytes())
    b[len(b) // 2] ^= 1
    (obj / victim).write_bytes(bytes(b))
    code, out, err = run_cli("dataset", "check", str(ds), "--deep")
    assert code == 1 and "damaged" in out and victim in out, (out, err)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_exits_130_and_leaves_the_dataset_unchanged(glove_case, sig, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(glove_case["base"], ds, symlinks=True)
    p = _writer_in_commit_window(glove_case, ds)
    p.send_signal(sig)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert err.strip().splitlines()[-1] == f"interrupted; {ds} unchanged"
    assert "Traceback" not in err
    assert state(ds, glove_case["rels"])["tables"] == glove_case["old"]["tables"]
    assert snapshot.leftovers(ds) == []


@pytest.mark.parametrize("point", [1, 2, 3, 4, 5])
def test_disk_error_while_writing_is_one_line_and_keeps_the_old_snapshot(glove_case, point, tmp_path, monkeypatch, run_cli):
    ds = tmp_path / "ds"
    shutil.copytree(glove_case["base"], ds, symlinks=True)
    monkeypatch.setenv(snapshot.FAULT_ENV, f"oserror:{point}")
    code, out, err = run_cli("-q", *glove_case["args"], "--out", str(ds))
    monkeypatch.delenv(snapshot.FAULT_ENV)
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "No space left on device" in lines[0] and f"{ds} unchanged (snapshot 1)" in lines[0]
    assert state(ds, glove_case["rels"])["tables"] == glove_case["old"]["tables"]
    assert run_cli("-q", *glove_case["args"], "--out", str(ds))[0] == 0
    assert snapshot.leftovers(ds) == []


def test_real_write_error_names_the_path(glove_case, tmp_path, monkeypatch, run_cli):
    """A real OSError from the filesystem layer (EROFS on the staging directory) is one line naming the path."""
    ds = tmp_path / "ds"
    shutil.copytree(glove_case["base"], ds, symlinks=True)
    real_mkdir = Path.mkdir

    def mkdir(self, *a, **k):
        if "staging" in self.parts:
            raise OSError(30, "Read-only file system", str(self))
        return real_mkdir(self, *a, **k)

    monkeypatch.setattr(Path, "mkdir", mkdir)
    code, out, err = run_cli("-q", *glove_case["args"], "--out", str(ds), "--force")
    monkeypatch.undo()
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert "Read-only file system" in err and "staging" in err and "unchanged" in err
    assert state(ds, glove_case["rels"])["tables"] == glove_case["old"]["tables"]


# ---------------------------------------------------------------------------------------------- concurrency
CONC = {"pairs": 0, "complete": 0}


@pytest.mark.parametrize("rep", range(2))
def test_two_ingests_at_once_lose_nothing(glove_case, rep, tmp_path):
    a, b = glove_case["root"] / "A", glove_case["root"] / "B"
    ds = tmp_path / "ds"
    procs = [hp("ingest", "glove", str(x), "--out", str(ds)) for x in ((a, b) if rep % 2 == 0 else (b, a))]
    res = [(p.wait(timeout=120), p.communicate()) for p in procs]
    CONC["pairs"] += 1
    assert [r[0] for r in res] == [0, 0], [r[1][1] for r in res]
    seen = state(ds, glove_case["rels"])
    assert seen["tables"] == glove_case["new"]["tables"] or seen["tables"]["glove"] == glove_case["new"]["tables"]["glove"]
    assert seen["snapshot"] == 2 and snapshot.leftovers(ds) == []
    CONC["complete"] += 1


def test_second_writer_stops_naming_the_holder(glove_case, tmp_path, run_cli):
    ds = tmp_path / "ds"
    shutil.copytree(glove_case["base"], ds, symlinks=True)
    holder = _writer_in_commit_window(glove_case, ds)
    try:
        code, out, err = run_cli("--wait", "0.3", "-q", "ingest", "glove", str(glove_case["root"] / "A"), "--out", str(ds), "--force")
        assert code == 1 and len(err.strip().splitlines()) == 1
        assert f"pid {holder.pid}" in err and "ingest glove" in err and "nothing was written" in err
    finally:
        holder.kill()   # a dead holder's lock is released by the kernel
        holder.communicate()
    CONC["pairs"] += 1
    assert state(ds, glove_case["rels"])["tables"] == glove_case["old"]["tables"]
    # the stale lock of the killed holder does not block the next writer
    assert run_cli("--wait", "0", "-q", *glove_case["args"], "--out", str(ds))[0] == 0
    assert state(ds, glove_case["rels"])["tables"] == glove_case["new"]["tables"]
    CONC["complete"] += 1


def test_fit_while_ingesting_records_what_it_read(glove_case, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(glove_case["base"], ds, symlinks=True)
    ing = hp(*glove_case["args"], "--out", str(ds))
    fit = hp("fit", "synergies", "--in", str(ds), "--no-weights")
    assert ing.wait(timeout=120) == 0, ing.communicate()[1]
    code = fit.wait(timeout=120)
    err = fit.communicate()[1]
    assert code == 0, err
    CONC["pairs"] += 1
    snapshot.release_all_pins()
    m = json.loads((ds / "manifest.json").read_text())
    fit_run = next(r for r in m["runs"] if r["stage"] == "fit.synergies")
    # the recorded hash is the hash of the glove version of the snapshot it read (old or new, never a mix)
    want = {glove_case["old"]["snapshot"]: glove_case["old"]["hashes"]["glove"], 2: m["entries"]["glove"]["sha256"]}
    assert fit_run["input_tables"]["glove"] == want[fit_run["input_snapshot"]]
    CONC["complete"] += 1


def test_ctrl_c_with_worker_processes_is_one_line(tmp_path):
    """Ctrl-C reaches the whole process group: workers stay quiet, the parent stops them and says one line."""
    ds = tmp_path / "new"
    # every subject's frames, a task each (75): the run outlasts the signal on a fast host (one subject's 15 finished
    # before it once, under a full test run)
    p = hp("ingest", "rgbd", str(RGBD_SRC), "--out", str(ds), "--jobs", "2", "--chunk", "1", start_new_session=True)
    deadline = time.monotonic() + 60
    kids = []
    while not kids and time.monotonic() < deadline and p.poll() is None:
        kids = subprocess.run(["pgrep", "-P", str(p.pid)], capture_output=True, text=True).stdout.split()
        time.sleep(0.05)
    if p.poll() is not None:
        pytest.skip("the ingest finished before its workers could be interrupted")
    os.killpg(p.pid, signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130 and err.strip() == f"interrupted; {ds} unchanged", err
    assert not ds.exists()   # a new dataset with nothing committed is not left behind
    time.sleep(0.5)
    assert all(not os.path.exists(f"/proc/{k}") or "zombie" in open(f"/proc/{k}/status").read().lower() for k in kids)


@pytest.mark.parametrize("after", [0.0, 0.8])
def test_ctrl_c_under_a_local_dask_cluster_is_one_line(tmp_path, after):
    """--scheduler local:2: a Ctrl-C to the process group while the fork server imports distributed (after=0) or while
    the cluster's workers start (0.8 s later) is the one line too: the fork server and the workers it forks have
    SIGINT blocked from the start (no KeyboardInterrupt traceback from inside their imports), and the half-started
    cluster is closed before the command exits (no "Exception ignored in atexit callback: close_clusters …")."""
    pytest.importorskip("distributed")
    ds = tmp_path / "g1"
    p = hp("ingest", "glove", str(REPO / "sample_data" / "glove"), "--out", str(ds), "--scheduler", "local:2",
           start_new_session=True)
    deadline, server = time.monotonic() + 60, []
    while not server and time.monotonic() < deadline and p.poll() is None:
        kids = subprocess.run(["pgrep", "-P", str(p.pid)], capture_output=True, text=True).stdout.split()
        server = [k for k in kids if "multiprocessing.forkserver" in _cmdline(k)]
        time.sleep(0.02)
    time.sleep(after)
    if p.poll() is not None:
        pytest.skip("the ingest finished before it could be interrupted")
    os.killpg(p.pid, signal.SIGINT)
    out, err = p.communicate(timeout=90)
    assert p.returncode == 130 and err.strip() in (f"interrupted; {ds} unchanged", "interrupted; nothing was written"), err
    assert not ds.exists()


def _cmdline(pid: str) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


@pytest.mark.parametrize("point", [3, 5, 6])
def test_kill_while_importing_an_older_dataset_loses_nothing(glove_case, point, tmp_path, run_cli):
    """A dataset of an older handpipe (real directories + manifest.json) is imported as snapshot 1 by the next
    writer; a kill during that import leaves its tables readable and the repair ends with nothing left over."""
    legacy = tmp_path / "legacy"
    df = io.read_table(glove_case["base"] / "glove")
    io.write_table(legacy / "glove", df, "glove")
    (legacy / "manifest.json").write_text(json.dumps({"handpipe_manifest": 1, "runs": [
        {"stage": "ingest.glove", "key": None, "fingerprint": "x", "finished": "then",
         "outputs": {"glove": {"path": "glove", "rows": len(df)}}}]}))
    code, _, err = hp_run(*glove_case["args"], "--out", str(legacy), env={snapshot.FAULT_ENV: f"kill:{point}"})
    STATS["kills"] += 1
    assert code == -signal.SIGKILL, err
    snapshot.release_all_pins()
    assert len(io.read_table(legacy / "glove")) == len(df) and len(pd.read_parquet(legacy / "glove")) == len(df)
    STATS["whole"] += 1
    code, out, err = run_cli("dataset", "check", str(legacy), "--repair")
    assert code == 0, out + err
    assert len(io.read_table(legacy / "glove")) == len(df) and snapshot.leftovers(legacy) == []


def test_zz_report_counts(capsys):
    """Prints the totals quoted in the issue's closing note (runs last in this file)."""
    with capsys.disabled():
        print(f"\nfault injection: {STATS['kills']} kills tried / {STATS['whole']} whole snapshots; "
              f"{CONC['pairs']} concurrent pairs / {CONC['complete']} with nothing lost")


def test_ctrl_c_while_a_class_is_created_is_an_interrupt(monkeypatch):
    """Ctrl-C that lands in a descriptor's __set_name__ (a dataclass field, a cached_property: a module the command
    imports lazily) reaches the CLI as Python 3.11's RuntimeError around the KeyboardInterrupt: still the
    one-line interrupt and exit code 130, not a traceback."""
    from handpipe.pipeline import cli

    class Interrupting:
        def __set_name__(self, owner, name):
            raise KeyboardInterrupt

    class Command:
        def main(self, **kw):
            type("Lazy", (), {"field": Interrupting()})

    seen = []
    real = cli._interrupted
    monkeypatch.setattr(cli, "_interrupted", lambda: seen.append(1) or real())
    monkeypatch.setattr(cli, "root_command", lambda: Command())
    assert cli.main(["fit", "retarget"]) == 130 and seen == [1]

    class Failing:
        def __set_name__(self, owner, name):
            raise ValueError("a real error")

    class Other:
        def main(self, **kw):
            type("Lazy", (), {"field": Failing()})

    monkeypatch.setattr(cli, "root_command", lambda: Other())
    with pytest.raises((RuntimeError, ValueError)):   # any other error in __set_name__ is not an interrupt
        cli.main(["fit", "retarget"])


def _swallowed_ctrl_c() -> None:
    """A Ctrl-C that library code catches and ignores (Cython's module init does, while scipy imports)."""
    try:
        signal.raise_signal(signal.SIGINT)
    except KeyboardInterrupt:
        pass


@pytest.mark.parametrize("where", ["compute", "staging"])
def test_a_ctrl_c_that_library_code_swallows_still_stops_the_command(glove_case, tmp_path, run_cli, monkeypatch, where):
    """The handler latches the interrupt (pipeline/interrupts.py): the runner raises it again before the commit,
    so the command says the one line, exits 130 and the dataset keeps its old snapshot."""
    import functools

    from handpipe.pipeline import runner

    ds = tmp_path / "ds"
    shutil.copytree(glove_case["base"], ds, symlinks=True)
    if where == "compute":
        real = runner.run_stage

        def run_stage(stage, dataset, params, files, compute, **kw):
            @functools.wraps(compute)
            def swallowing(*a):
                out = compute(*a)
                _swallowed_ctrl_c()
                return out
            return real(stage, dataset, params, files, swallowing, **kw)
        monkeypatch.setattr(runner, "run_stage", run_stage)
    else:   # after the tables are staged, before the commit
        real_fp = snapshot.fault_point
        monkeypatch.setattr(snapshot, "fault_point", lambda n: _swallowed_ctrl_c() if n == 1 else real_fp(n))
    # Ctrl-C's default action, as in a terminal: a test run started in the background (`make test &`) ignores
    # SIGINT, and the command leaves an ignored SIGINT ignored
    ignored = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        code, out, err = run_cli(*glove_case["args"], "--out", str(ds), "--jobs", "1")
        assert code == 130 and err.strip() == f"interrupted; {ds} unchanged", err
        assert state(ds, glove_case["rels"])["tables"] == glove_case["old"]["tables"] and snapshot.leftovers(ds) == []
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler   # the command's handler is gone again
    finally:
        signal.signal(signal.SIGINT, ignored)
    monkeypatch.undo()
    assert run_cli(*glove_case["args"], "--out", str(ds), "--jobs", "1")[0] == 0   # nothing latched for the next command
