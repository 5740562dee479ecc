"""Partition tasks that write their own parts; the same tables whatever runs them (one process, a local
pool, a real Dask LocalCluster), a worker killed mid-run, and the one-line errors of a cluster run."""
from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from handpipe.pipeline import config, io, runner
from handpipe.stages.glove import formats as fmt

distributed = pytest.importorskip("distributed")
_CLI: list = []


@pytest.fixture(scope="module", autouse=True)
def _cli(run_cli):
    _CLI[:] = [run_cli]


def run_cli(*args: str):
    return _CLI[0](*args)


def _write_faulty_graspdb(path: Path, n: int, seed: int = 0, start: str = "2014-05-01T10:00:00") -> None:
    """A fixed-width GraspDB file (18-sensor: DIP = 2/3 PIP) with a comment line, a short line, a blank line
    and time going backwards at places that fall inside chunks."""
    rng = np.random.default_rng(seed)
    v = np.clip(np.cumsum(rng.normal(0, 0.01, (n, fmt.N_SLOTS)), 0), -3, 3)
    for d, p in ((6, 5), (10, 9), (14, 13), (18, 17)):
        v[:, d] = np.round(v[:, p] * 1e5) / 1e5 * 2 / 3
    fmt.write_graspdb(path, v, np.arange(n) / 100.0, start)
    lines = path.read_bytes().split(b"\n")
    lines[n // 3] = b"# operator note"
    lines[n // 2] = lines[n // 2][:50]
    lines[2 * n // 3] = lines[2 * n // 3 - 300]   # a timestamp 3 s in the past
    lines.insert(3 * n // 4, b"")
    path.write_bytes(b"\n".join(lines))


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("glove_in")
    _write_faulty_graspdb(d / "01_ex01-rad-001-grasp-su01.txt", 6000)
    _write_faulty_graspdb(d / "02_ex01-rad-002-grasp-su02.txt", 2500, seed=1, start="2014-05-01T11:00:00")
    return d


@pytest.fixture(scope="module")
def cluster():
    """A real Dask cluster: 2 worker processes, TCP on 127.0.0.1."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", protocol="tcp",
                      dashboard_address=":0") as c, Client(c) as client:
        yield c, client


def _tables(ds: Path) -> dict[str, pd.DataFrame]:
    return {t: io.read_table(ds / t) for t in ("glove", "glove_sensors", "quarantine/glove.parquet")}


def _parts(ds: Path) -> dict[str, bytes]:
    """Every file of the dataset's tables, by its path in the table (snapshot object directories differ per run)."""
    out = {}
    for t in ("glove", "glove_sensors", "quarantine/glove.parquet", "frames", "markers", "palm_pose", "fingertips",
              "subjects/subjects.parquet", "quarantine/rgbd.parquet"):
        root = io.pinned_path(ds / t)
        if root.is_file():
            out[t] = root.read_bytes()
        for d, _, names in os.walk(root, followlinks=True):
            for n in names:
                out[os.path.join(t, os.path.relpath(os.path.join(d, n), root))] = Path(d, n).read_bytes()
    assert out, f"no tables in {ds}"
    return out


def _manifest(ds: Path) -> dict:
    run = json.loads((ds / "manifest.json").read_text())["runs"][-1]
    return {k: v for k, v in run.items() if k not in ("argv", "started", "finished", "timings_s", "host")}


def _ingest(src: Path, ds: Path, *extra: str) -> None:
    code, out, err = run_cli("ingest", "glove", str(src), "--out", str(ds), "--chunk-mb", "0.2", *extra)
    assert code == 0, err + out


@pytest.fixture(scope="module")
def whole(recordings, tmp_path_factory) -> Path:
    """The reference: one task per file (no chunks), in this process."""
    ds = tmp_path_factory.mktemp("whole") / "ds"
    code, out, err = run_cli("ingest", "glove", str(recordings), "--out", str(ds), "--chunk-mb", "0")
    assert code == 0, err
    return ds


def test_chunks_give_the_rows_of_one_task_per_file(recordings, whole, tmp_path):
    ds = tmp_path / "ds"
    _ingest(recordings, ds, "--jobs", "1")
    assert len(list((ds / "glove").rglob("part-*.parquet"))) >= 8, "the 1.4 MB file is split into 0.2 MB chunks"
    a, b = _tables(whole), _tables(ds)
    for t in a:
        pd.testing.assert_frame_equal(a[t], b[t])
    q = b["quarantine/glove.parquet"]
    # the faults are found at their true line numbers (comment and blank lines are not data rows)
    short = q[q["reason"].str.startswith("expected 30 space-separated fields")]
    back = q[q["reason"].str.startswith("expected timestamps not going backwards")]
    assert 6000 // 2 + 1 in set(short["line"]) and 2 * 6000 // 3 + 1 in set(back["line"])
    for t in ("glove", "glove_sensors"):
        assert io.table_metadata(whole / t) == io.table_metadata(ds / t)
    assert _manifest(whole)["summary"] == _manifest(ds)["summary"]
    rows = lambda d: {t: (o["path"], o["rows"]) for t, o in _manifest(d)["outputs"].items()}   # noqa: E731 - files differ
    assert rows(ds) == rows(whole)


def test_same_tables_with_jobs_1_jobs_2_and_a_local_cluster(recordings, tmp_path):
    runs = {}
    for name, extra in (("j1", ("--jobs", "1")), ("j2", ("--jobs", "2")), ("cluster", ("--scheduler", "local:2"))):
        _ingest(recordings, tmp_path / name, *extra)
        runs[name] = tmp_path / name
    ref = _parts(runs["j1"])
    for name in ("j2", "cluster"):
        assert _parts(runs[name]) == ref, f"{name}: every Parquet file byte-identical to --jobs 1"
        assert _manifest(runs[name]) == _manifest(runs["j1"])
    # and the Parquet schema is the table's
    f = next((runs["cluster"] / "glove").rglob("part-*.parquet"))
    assert b"handpipe.schema" in b"".join(pq.read_schema(f).metadata)


def test_a_command_stopped_while_its_workers_run_leaves_no_pool_thread_behind(recordings, tmp_path, monkeypatch):
    """Ctrl-C while the worker processes run: the pool is shut down without waiting and its workers terminated,
    and the CLI joins the pool's manager thread before it returns.  Left to the interpreter's exit,
    concurrent.futures' atexit hook could race that thread closing its wake-up pipe: an 'OSError: Bad file
    descriptor' traceback after the one-line message (seen ~1 run in 100 on a loaded host)."""
    import threading
    from concurrent.futures import process

    from handpipe.pipeline import interrupts

    def ctrl_c_after_the_first_task():
        raise KeyboardInterrupt
    monkeypatch.setattr(interrupts, "check", ctrl_c_after_the_first_task)
    code, out, err = run_cli("ingest", "glove", str(recordings), "--out", str(tmp_path / "ds"), "--chunk-mb", "0.2",
                             "--jobs", "2")
    assert code == 130 and err.strip() == f"interrupted; {tmp_path / 'ds'} unchanged", err
    left = [t for t in threading.enumerate() if isinstance(t, process._ExecutorManagerThread) and t.is_alive()]
    assert left == [], left


def test_local_cluster_workers_come_ready_from_a_fork_server():
    """--scheduler local:N: each worker is forked by a fork server (not by this process, whose other threads may hold
    locks; not spawned, which imports everything again per worker) that has imported handpipe's modules already."""
    from handpipe.pipeline import executors

    with executors.partition_executor(2, "local:2", 2) as ex:
        got = executors.run_partitions(ex, eval, ["(__import__('os').getppid(), 'handpipe.schemas' in __import__('sys').modules)"] * 2)
    assert all(ppid != os.getpid() and preloaded for ppid, preloaded in got), got


def test_a_worker_killed_after_the_first_part_does_not_change_the_result(recordings, cluster, tmp_path):
    c, client = cluster
    ref = tmp_path / "ref"
    _ingest(recordings, ref, "--jobs", "1", "--chunk-mb", "0.1")
    ds = tmp_path / "ds"
    pids = client.run(os.getpid)
    victim = next(iter(pids.values()))
    seen: dict[str, int] = {}

    def kill_after_first_part() -> None:
        deadline = time.time() + 60
        while time.time() < deadline:
            parts = list((ds / runner.TMP_DIR).rglob("part-*.parquet")) if ds.exists() else []
            if parts:
                seen["parts_before_kill"] = len(parts)
                os.kill(victim, signal.SIGKILL)
                return
            time.sleep(0.002)

    th = threading.Thread(target=kill_after_first_part)
    th.start()
    _ingest(recordings, ds, "--scheduler", c.scheduler_address, "--chunk-mb", "0.1")
    th.join()
    n_parts = len(list((ds / "glove").rglob("part-*.parquet")))
    assert 0 < seen.get("parts_before_kill", 0) < 2 * n_parts, "the worker died while partitions were still to run"
    assert _parts(ds) == _parts(ref)
    assert not list(ds.rglob(".*tmp*")), "no temp files of the killed task are left"


def test_a_worker_that_cannot_open_an_input_names_the_path(recordings, cluster, tmp_path):
    """Inputs must be on a filesystem every worker sees: the task that cannot open its file says which."""
    from handpipe.pipeline import glove_partitions as gp
    from handpipe.pipeline.cmd_glove import discover
    from handpipe.pipeline.errors import InputError

    c, client = cluster
    src = tmp_path / "in"
    src.mkdir()
    victim = src / "03_ex01-rad-003-grasp-su03.txt"
    victim.write_bytes((recordings / "02_ex01-rad-002-grasp-su02.txt").read_bytes())
    opts = {"layout": None, "calibration": None, "mapping": None, "annotations": None, "subject": None, "session": None,
            "rate": None, "var": None, "units": "auto", "time_column": None, "threads": 1}
    tasks = gp.plan(discover([src], None), opts, True, 200_000)
    victim.unlink()   # the coordinator saw it; the workers do not
    ctx = runner.StageContext(tmp_path / "staging", {t: t for t in gp.TABLES})
    for t in tasks:
        t["ctx"] = ctx
    with runner.partition_executor(1, c.scheduler_address) as ex, pytest.raises(InputError, match=str(victim)) as e:
        gp.ingest(tasks, ex, runner_mod=runner)
    assert "\n" not in str(e.value)


def test_unreachable_scheduler_is_one_line_and_writes_nothing(recordings, tmp_path, monkeypatch):
    from handpipe.pipeline import executors

    monkeypatch.setattr(executors, "SCHEDULER_TIMEOUT_S", 2)
    ds = tmp_path / "ds"
    code, out, err = run_cli("ingest", "glove", str(recordings), "--out", str(ds), "--scheduler", "tcp://127.0.0.1:9")
    assert code == 1
    line = " ".join(err.split())
    assert "tcp://127.0.0.1:9" in line and "could not reach" in line and len(err.strip().splitlines()) <= 2
    assert not ds.exists(), "nothing written"


def test_unreadable_input_path_is_one_line_and_writes_nothing(tmp_path):
    ds = tmp_path / "ds"
    missing = tmp_path / "nowhere" / "x.txt"
    code, out, err = run_cli("ingest", "glove", str(missing), "--out", str(ds), "--scheduler", "local:1")
    assert code == 1 and str(missing) in " ".join(err.split())
    assert not ds.exists()


def test_scheduler_from_flag_env_and_study_config(tmp_path, monkeypatch):
    monkeypatch.delenv(runner.SCHEDULER_ENV, raising=False)
    monkeypatch.setattr(config, "RUNNER", {})
    assert runner.resolve_scheduler(None) is None
    config.apply_runner_section(config.load_config(_toml(tmp_path, '[runner]\nscheduler = "tcp://10.0.0.5:8786"\n')), None)
    assert runner.resolve_scheduler(None) == "tcp://10.0.0.5:8786"
    monkeypatch.setenv(runner.SCHEDULER_ENV, "local:3")
    assert runner.resolve_scheduler(None) == "local:3"
    assert runner.resolve_scheduler("tcp://h:1") == "tcp://h:1"
    for bad in ("local:0", "local:x", "somewhere"):
        with pytest.raises(runner.HandpipeError, match="--scheduler"):
            runner.resolve_scheduler(bad)
    with pytest.raises(runner.HandpipeError, match=r"\[runner\]"):
        config.apply_runner_section({"runner": {"schedular": "x"}}, Path("handpipe.toml"))
    config.RUNNER.clear()


def _toml(d: Path, text: str) -> Path:
    p = d / "handpipe.toml"
    p.write_text(text)
    return p


# ---------------------------------------------------------------- the runner interface (StageContext, staged)

def _glove_df(n: int, subject: str) -> pd.DataFrame:
    from handpipe.schemas import HUMAN24_JOINTS

    d = {"subject": [subject] * n, "session": ["1"] * n, "trial": ["t1"] * n, "frame": np.arange(n), "t": np.arange(n) / 100.0,
         "grasp": [None] * n, "object": [None] * n, "phase": ["rest"] * n}
    for j in HUMAN24_JOINTS + ("wrist_fe", "wrist_aa"):
        d[j] = np.linspace(0, 1, n)
    d["estimated"] = [""] * n
    return pd.DataFrame(d)


def test_compute_with_a_context_writes_parts_that_the_runner_commits(tmp_path):
    src = tmp_path / "in.txt"
    src.write_text("x")
    ds = tmp_path / "ds"
    seen = {}

    def compute(ctx: runner.StageContext) -> runner.StageOutput:
        seen["staging"] = ctx.staging
        assert ctx.staging.is_dir() and ctx.staging.resolve().is_relative_to(ds.resolve())
        p = ctx.part_path("glove", 3, {"subject": "S 1/a", "session": "1"})
        assert p.name == "part-00003.parquet" and p.parent.name == "session=1" and p.parent.parent.name == "subject=S%201%2Fa"
        io.write_part(p, _glove_df(4, "S 1/a"), "glove")
        io.write_part(ctx.part_path("glove", 7, {"subject": "S02", "session": "1"}), _glove_df(5, "S02"), "glove")
        return runner.StageOutput(tables={"glove_quarantine": pd.DataFrame({"source": [], "line": [], "reason": [], "content": []})},
                                  staged={"glove": ctx.table_root("glove")})

    r = runner.run_stage("ingest.glove", ds, {}, [src], compute)
    assert r.rows["glove"] == 9 and not seen["staging"].exists()
    back = io.read_table(ds / "glove")
    assert list(back["subject"]) == ["S 1/a"] * 4 + ["S02"] * 5
    # the footer of a part is the footer write_table writes
    io.write_table(tmp_path / "ref", _glove_df(5, "S02"), "glove")
    ref = pq.read_schema(next((tmp_path / "ref").rglob("*.parquet")))
    part = next(f for f in _parts(ds) if f.startswith("glove/subject=S02/"))
    assert pq.read_schema(io.pinned_path(ds / "glove") / part.removeprefix("glove/")).equals(ref, check_metadata=True)
    m = json.loads((ds / "manifest.json").read_text())["runs"][-1]
    assert m["outputs"]["glove"]["rows"] == 9


def test_a_failed_compute_leaves_no_parts_and_no_dataset(tmp_path):
    src = tmp_path / "in.txt"
    src.write_text("x")
    ds = tmp_path / "ds"

    def compute(ctx):
        io.write_part(ctx.part_path("glove", 0, {"subject": "S01", "session": "1"}), _glove_df(3, "S01"), "glove")
        raise runner.HandpipeError("bad input")

    with pytest.raises(runner.HandpipeError):
        runner.run_stage("ingest.glove", ds, {}, [src], compute)
    assert not ds.exists()


def test_a_staged_part_of_another_table_is_refused(tmp_path):
    src = tmp_path / "in.txt"
    src.write_text("x")

    def compute(ctx):
        io.write_part(ctx.part_path("glove", 0, {"subject": "S01", "session": "1"}), _glove_df(3, "S01"), "glove")
        return runner.StageOutput(tables={}, staged={"glove_sensors": ctx.table_root("glove")})

    with pytest.raises(Exception, match="expected a part of table 'glove_sensors'"):
        runner.run_stage("ingest.glove", tmp_path / "ds", {}, [src], compute)


@pytest.mark.parametrize("broken", [False, True])
def test_serial_captures_split_by_record_count(repo, tmp_path, broken):
    """A long serial capture is split by record count; one with a broken record is read in one piece
    (re-synchronising runs across chunk ends) — either way the rows of one task per file."""
    src = tmp_path / "in" / "su02"
    src.mkdir(parents=True)
    (src / "calibration.json").write_bytes((repo / "sample_data/glove/serial/su02/calibration.json").read_bytes())
    rng = np.random.default_rng(3)
    raw = np.clip(np.cumsum(rng.integers(-2, 3, (30000, 22)), 0) + 128, 1, 254).astype(np.uint8)
    cap = src / "su02_09_long-hold.raw"
    fmt.write_serial_capture(cap, raw)
    if broken:
        b = bytearray(cap.read_bytes())
        del b[24 * 17000 + 5: 24 * 17000 + 9]   # a record lost 4 bytes in the middle of a chunk
        cap.write_bytes(bytes(b))
    ref, ds = tmp_path / "ref", tmp_path / "ds"
    for out, mb in ((ref, "0"), (ds, "0.1")):
        code, o, err = run_cli("ingest", "glove", str(tmp_path / "in"), "--out", str(out), "--rate", "100", "--chunk-mb", mb, "--jobs", "2")
        assert code == 0, err
    n_parts = len(list((ds / "glove").rglob("part-*.parquet")))
    assert n_parts == (1 if broken else 8)
    a, b = _tables(ref), _tables(ds)
    for t in a:
        pd.testing.assert_frame_equal(a[t], b[t])
    assert len(a["quarantine/glove.parquet"]) == (1 if broken else 0)
    assert _manifest(ref)["summary"] == _manifest(ds)["summary"]


def test_rgbd_tables_are_the_same_on_a_local_cluster(cluster, tmp_path):
    import rgbd_synth as rs

    rs.make_session(tmp_path / "rec" / "S2_t1", 6, seed=1, n_open=1)
    runs = {}
    addr = cluster[0].scheduler_address   # the module's LocalCluster (2 workers, TCP on 127.0.0.1)
    for name, extra in (("j1", ("--jobs", "1")), ("j2", ("--jobs", "2")), ("cluster", ("--scheduler", addr)),
                        ("local2", ("--scheduler", "local:2"))):
        ds = tmp_path / name
        code, out, err = run_cli("ingest", "rgbd", str(tmp_path / "rec"), "--out", str(ds), "--chunk", "2", *extra)
        assert code == 0, err
        runs[name] = _parts(ds)
    assert runs["j2"] == runs["j1"] and runs["cluster"] == runs["j1"] and runs["local2"] == runs["j1"]
    # every chunk task wrote its own part of each frame table (2 frames per task)
    n = len(io.read_table(tmp_path / "j1" / "frames"))
    assert n >= 6
    for t in ("frames", "markers", "palm_pose", "fingertips"):
        assert sorted(k for k in runs["j1"] if k.startswith(t + "/") and k.endswith(".parquet")) == \
            [f"{t}/subject=S2/session=1/part-{i:05d}.parquet" for i in range(-(-n // 2))]


def test_retarget_table_is_the_same_on_a_local_cluster(cluster, make_glove, tmp_path, monkeypatch):
    """fit retarget's recordings (pieces of a long one continuing each other's state) on a Dask cluster: the same
    table file, byte for byte, as in this process and on the local pool."""
    from handpipe.pipeline import retarget_pieces as pieces

    monkeypatch.setattr(pieces, "PIECE_ROWS", 256)   # planned here: the long recording is cut into pieces
    src = tmp_path / "src"
    g = make_glove(n_subjects=2, trials_per_grasp=1, frames=300, seed=4)
    io.write_table(src / "glove", g, "glove")
    addr = cluster[0].scheduler_address
    files = {}
    for name, extra in (("j1", ("--jobs", "1")), ("j2", ("--jobs", "2")), ("cluster", ("--scheduler", addr))):
        ds = tmp_path / name
        shutil.copytree(src, ds, symlinks=True)
        code, out, err = run_cli("fit", "retarget", "--in", str(ds), "--robot", "dexmart", "--max-iter", "20", *extra)
        assert code == 0, err
        files[name] = io.pinned_path(ds / "retarget" / "dexmart.parquet").read_bytes()
        assert _manifest(ds)["summary"]["frames"] == len(g)
    assert files["j2"] == files["j1"] and files["cluster"] == files["j1"]


def test_a_retarget_worker_that_cannot_open_the_input_names_the_file(cluster, make_glove, tmp_path):
    from handpipe.pipeline import retarget_pieces as pieces
    from handpipe.pipeline.errors import InputError

    io.write_table(tmp_path / "ds" / "glove", make_glove(n_subjects=1, trials_per_grasp=1, frames=40, seed=2), "glove")
    p = pieces.plan(tmp_path / "ds" / "glove", tips=False)
    src = {"root": p["root"], "files": p["files"], "columns": p["columns"], "shown": "ds/glove"}
    task = {**p["tasks"][0], "setup": None, "parts_dir": str(tmp_path / "parts"), "source": src}
    victim = Path(p["files"][task["recs"][0]["runs"][0][0]])
    victim.unlink()   # the coordinator planned from it; the worker does not see it
    with runner.partition_executor(1, cluster[0].scheduler_address) as ex, pytest.raises(InputError, match=str(victim)) as e:
        runner.run_partitions(ex, pieces.run_task, [task])
    assert "\n" not in str(e.value) and "ds/glove" in str(e.value)


def test_chunks_below_the_floor_are_refused_with_one_line(recordings, tmp_path):
    # 1 kB chunks would make a task of every 4 lines (a 236 MB file: 236,000 tasks); 0 still means one per file
    ds = tmp_path / "ds"
    code, out, err = run_cli("ingest", "glove", str(recordings), "--out", str(ds), "--chunk-mb", "0.001")
    assert code == 1 and not ds.exists()
    msg = (err + out).strip()
    assert len(msg.splitlines()) == 1 and "--chunk-mb: expected 0 (one task per file) or at least 0.1 (MB), found 0.001" in msg


def test_scan_batches_reads_what_a_dataset_scan_reads(tmp_path):
    """io.scan_batches reads the files with pq.ParquetFile (importing pyarrow.dataset imports pandas): the same rows,
    columns and hive partition values (decoded, as strings) as pyarrow.dataset, and a row count without columns."""
    import pyarrow as pa
    import pyarrow.dataset as pads

    for s in ("S1", "S 2"):
        p = tmp_path / f"subject={s.replace(' ', '%20')}"
        p.mkdir()
        pq.write_table(pa.table({"frame": np.arange(5), "x": np.arange(5) * 1.5}), p / "part-0.parquet")
    ds = pads.dataset(str(tmp_path), format="parquet",
                      partitioning=pads.partitioning(pa.schema([("subject", pa.string())]), flavor="hive"))
    for cols in (["subject", "frame", "x"], ["x", "subject"], ["frame"], ["nope"]):
        batches = list(io.scan_batches(tmp_path, cols, 3))
        assert max(b.num_rows for b in batches) <= 3
        got = pa.Table.from_batches(batches)
        want = ds.to_table(columns=[c for c in cols if c in ds.schema.names])
        assert got.num_rows == 10 and got.column_names == want.column_names
        assert got.equals(want)
    assert sorted(set(pa.Table.from_batches(list(io.scan_batches(tmp_path, ["subject"], 4))).column("subject").to_pylist())) == ["S 2", "S1"]
