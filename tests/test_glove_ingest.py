"""``handpipe ingest glove`` end to end: tables, labels, quarantine, --max-bad-fraction, skip/force, real data."""
from __future__ import annotations

import json
from datetime import datetime

import numpy as np
import pandas as pd
import pytest

from handpipe.pipeline import io
from handpipe.pipeline.errors import InputError
from handpipe.schemas import HUMAN24_JOINTS
from handpipe.stages.glove import formats as F
from handpipe.stages.glove.calibration import GainOffsetCalibration
from handpipe.stages.glove.layouts import load_layout
from handpipe.stages.glove.mapping import load_mapping

START = datetime(2014, 11, 28, 8, 42, 28, 39000)
L22 = load_layout("cyberglove22")


def _session(root, n=400):
    """A GraspDB text recording with annotations + a serial capture with its calibration and a trials CSV."""
    rng = np.random.default_rng(0)
    m = load_mapping("default", L22)
    sens = np.radians(30) * np.sin(np.linspace(0, 3, n))[:, None] * rng.uniform(0.2, 1, 22)
    joints = m.apply(sens)
    slots = np.zeros((n, 23))
    slots[:, L22.active_slots] = sens
    (root / "gdb").mkdir(parents=True)
    F.write_graspdb(root / "gdb" / "03_ex01-rad-007-grasp-su02.txt", slots, np.arange(n) * 0.016, START)
    F.write_graspdb_annotations(root / "gdb" / "03_ex01-rad-007-grasp-su02_annot-.txt", [(1, 100, "rest"), (101, 250, "reach")])
    cal = GainOffsetCalibration(L22.sensors, np.full(22, 0.01), np.full(22, 128.0))
    raw = np.clip(np.rint(cal.invert(sens)), 1, 255).astype(np.uint8)
    (root / "ser").mkdir()
    F.write_serial_capture(root / "ser" / "s05_t1.raw", raw)
    cal.save(root / "ser" / "calibration.json")
    (root / "ser" / "trials.csv").write_text("file,trial,subject,grasp,object,rate_hz,task\ns05_t1.raw,s05_t1,S5,circular_power,ball,100,hold\n")
    return joints, cal.apply(raw)


def test_ingest_session_tables_and_labels(run_cli, tmp_path):
    joints, ser_sensors = _session(tmp_path / "in")
    ds = tmp_path / "ds"
    code, out, err = run_cli("ingest", "glove", str(tmp_path / "in"), "--out", str(ds))
    assert code == 0, err
    g = io.read_table(ds / "glove")
    s = io.read_table(ds / "glove_sensors")
    assert len(g) == len(s) == 800
    assert list(g.columns[:8]) == ["subject", "session", "trial", "frame", "t", "grasp", "object", "phase"]
    gd = g[g.trial == "03_ex01-rad-007-grasp-su02"].sort_values("frame")
    # GraspDB names give subject, session and object; the annotation sidecar gives the phase
    assert set(gd.subject) == {"su02"} and set(gd.session) == {"ex01"} and set(gd.object) == {"bottle"}
    assert gd.phase.iloc[0] == "rest" and gd.phase.iloc[150] == "reach" and pd.isna(gd.phase.iloc[300])
    np.testing.assert_allclose(gd[list(HUMAN24_JOINTS)].to_numpy(), joints[:, :24], atol=2e-5)  # 1e-5 rad text quantisation
    assert gd.t.iloc[-1] == pytest.approx(399 * 0.016)
    assert set(gd.estimated) == {"index_cmc,middle_cmc"}
    sd = s[s.trial == "s05_t1"].sort_values("frame")
    assert set(sd.subject) == {"S5"} and set(sd.grasp) == {"circular_power"} and set(sd.object) == {"ball"}
    np.testing.assert_allclose(sd[list(L22.sensors)].to_numpy(), ser_sensors)
    assert sd.t.iloc[1] == pytest.approx(0.01)  # trials.csv rate_hz
    assert g.frame.dtype == np.int64 and g.t.dtype == np.float64
    # readable by pandas, DuckDB and Polars directly
    import duckdb
    import polars as pl

    assert len(pd.read_parquet(ds / "glove")) == 800
    assert duckdb.sql(f"select count(*) from read_parquet('{ds}/glove/**/*.parquet', hive_partitioning=1)").fetchall()[0][0] == 800
    assert pl.scan_parquet(f"{ds}/glove_sensors/**/*.parquet").select(pl.len()).collect().item() == 800
    meta = io.table_metadata(ds / "glove_sensors")
    assert meta["extra"]["glove_layouts"] == ["cyberglove22"] and meta["schema"]["units"]["index_pipj"] == "rad"
    m = json.loads((ds / "manifest.json").read_text())["runs"][-1]
    assert m["stage"] == "ingest.glove" and m["outputs"]["glove"]["rows"] == 800
    assert any(i["path"].endswith("calibration.json") for i in m["inputs"]) and any(i["path"].endswith("_annot-.txt") for i in m["inputs"])
    # unchanged inputs: skipped; --force re-runs
    code, out, err = run_cli("ingest", "glove", str(tmp_path / "in"), "--out", str(ds))
    assert code == 0 and "skipped" in err
    code, out, err = run_cli("ingest", "glove", str(tmp_path / "in"), "--out", str(ds), "--force")
    assert code == 0 and "skipped" not in err
    # worker processes give the same tables
    code, _, err = run_cli("ingest", "glove", str(tmp_path / "in"), "--out", str(tmp_path / "ds2"), "--jobs", "2")
    assert code == 0, err
    pd.testing.assert_frame_equal(io.read_table(tmp_path / "ds2" / "glove").sort_values(["trial", "frame"]).reset_index(drop=True),
                                  g.sort_values(["trial", "frame"]).reset_index(drop=True))


def _bad_file(path, n=300, bad_lines=(21, 31), backwards=()):
    v = np.round(np.random.default_rng(1).uniform(-1, 1, (n, 23)), 5)
    t = np.arange(n) * 0.016
    for i in backwards:
        t[i - 1] = t[i - 1] - 1.0
    F.write_graspdb(path, v, np.maximum(t, 0), START)
    lines = path.read_bytes().split(b"\n")
    for ln in bad_lines:
        lines[ln - 1] = lines[ln - 1][:31] + b"x" + lines[ln - 1][32:]   # a digit of the first angle
    path.write_bytes(b"\n".join(lines))


def test_quarantine_and_max_bad_fraction(run_cli, tmp_path):
    p = tmp_path / "in" / "rec.txt"
    p.parent.mkdir()
    _bad_file(p, backwards=(101,))
    ds = tmp_path / "ds"
    code, out, err = run_cli("ingest", "glove", str(p), "--out", str(ds), "--max-bad-fraction", "0.001")
    assert code == 1 and "3 of 300 rows" in err and "nothing written" in err
    assert not ds.exists()
    code, out, err = run_cli("ingest", "glove", str(p), "--out", str(ds))
    assert code == 0, err
    assert "quarantined 3 row(s)" in out
    q = io.read_table(ds / "quarantine" / "glove.parquet")
    assert sorted(q.line.tolist()) == [21, 31, 101]
    r = dict(zip(q.line, q.reason))
    assert "expected a number" in r[21] and "backwards" in r[101]
    g = io.read_table(ds / "glove")
    assert len(g) == 297 and 20 not in set(g.frame) and 100 not in set(g.frame)  # frame = data-row index, gaps kept
    assert (np.diff(g.sort_values("frame").t.to_numpy()) >= 0).all()


def test_empty_and_unknown_inputs_fail_cleanly(run_cli, tmp_path):
    (tmp_path / "empty.txt").write_bytes(b"")
    code, out, err = run_cli("ingest", "glove", str(tmp_path / "empty.txt"), "--out", str(tmp_path / "ds"))
    assert code == 1 and "empty" in err and not (tmp_path / "ds").exists()
    code, out, err = run_cli("ingest", "glove", str(tmp_path / "missing.txt"), "--out", str(tmp_path / "ds"))
    assert code == 1 and "found nothing there" in err
    raw = np.random.default_rng(2).integers(1, 255, (10, 22)).astype(np.uint8)
    F.write_serial_capture(tmp_path / "c.raw", raw)
    code, out, err = run_cli("ingest", "glove", str(tmp_path / "c.raw"), "--out", str(tmp_path / "ds"), "--rate", "100")
    assert code == 1 and "--calibration" in err and not (tmp_path / "ds").exists()
    code, out, err = run_cli("ingest", "glove", str(tmp_path / "c.raw"), "--out", str(tmp_path / "ds"))
    assert code == 1


def test_help_lists_units_and_defaults(run_cli):
    code, out, err = run_cli("ingest", "glove", "--help")
    assert code == 0
    for s in ("--max-bad-fraction", "Hz", "rad", "--layout", "--calibration", "--var", "0.01"):
        assert s in out, s


def test_real_graspdb14_ingest(run_cli, shared_data, tmp_path):
    ds = tmp_path / "ds"
    code, out, err = run_cli("ingest", "glove", str(shared_data / "graspdb14"), "--out", str(ds))
    assert code == 0, err
    g = io.read_table(ds / "glove")
    counts = g.groupby("trial").size().to_dict()
    assert counts == {"00_calib-rad-su01": 6674, "01_ex01-rad-002-grasp-su01": 231, "02_i_r_ex02-rad-021-grasp-su01": 2131,
                      "04_ex01-rad-045-grasp-su03": 276, "10_ex01-rad-003-grasp-su04": 1145}
    assert set(g.subject) == {"su01", "su03", "su04"}
    assert set(g[g.trial == "01_ex01-rad-002-grasp-su01"].object) == {"ball"}
    d = g.sort_values(["trial", "frame"])
    np.testing.assert_allclose(d.index_dip, 2 / 3 * d.index_pip)  # 18-sensor glove: DIP estimated
    info = json.loads((ds / "manifest.json").read_text())["runs"][-1]["summary"]["recording_info"]
    assert {i["layout"] for i in info} == {"cyberglove18"} and all(i["rate_hz"] == pytest.approx(62.5) for i in info)


def test_real_west_hogan_via_cli(run_cli, shared_data, tmp_path):
    d = shared_data / "west-hogan-synergies"
    ds = tmp_path / "ds"
    code, out, err = run_cli("ingest", "glove", str(d / "X_R2G_SUBJECTbyOBJECT_raw.mat"), "--out", str(ds),
                             "--format", "mat", "--var", "X_R2G_SUBJECTbyOBJECT")
    assert code == 0, err
    g = io.read_table(ds / "glove")
    # each subject x object cell holds repetitions whose clocks restart: one trial per repetition
    assert len(g.groupby(["subject", "trial"])) == 35 * 4 and g.subject.nunique() == 7 and g.t.min() == 0.0
    assert "X_R2G_SUBJECTbyOBJECT_raw_c1_rep1" in set(g.trial)
    code, out, err = run_cli("ingest", "glove", str(d / "X_R2G_bySubject.mat"), "--out", str(tmp_path / "ds2"),
                             "--format", "mat", "--var", "X_R2G_bySubject", "--rate", "100")
    assert code == 0, err
    assert len(io.read_table(tmp_path / "ds2" / "glove")) == 7 * 4000


def test_unreadable_file_fails_with_one_line(run_cli, tmp_path):
    import os

    p = tmp_path / "locked.txt"
    F.write_graspdb(p, np.zeros((5, 23)), np.arange(5) * 0.01, START)
    os.chmod(p, 0)
    try:
        if os.access(p, os.R_OK):
            pytest.skip("running as a user that can read mode-000 files (root)")
        code, out, err = run_cli("ingest", "glove", str(p), "--out", str(tmp_path / "ds"))
        assert code == 1 and "expected a readable file" in err and not (tmp_path / "ds").exists()
    finally:
        os.chmod(p, 0o644)


def test_config_file_sets_options(run_cli, tmp_path, monkeypatch):
    p = tmp_path / "in" / "rec.txt"
    p.parent.mkdir()
    _bad_file(p, bad_lines=(5, 6, 7, 8))          # 4 of 300 bad: above the default 1 %
    code, out, err = run_cli("ingest", "glove", str(p), "--out", str(tmp_path / "ds"))
    assert code == 1 and "--max-bad-fraction" in err
    (tmp_path / "handpipe.toml").write_text('[ingest.glove]\nmax-bad-fraction = 0.05\nlayout = "cyberglove22"\n')
    monkeypatch.chdir(tmp_path)
    code, out, err = run_cli("ingest", "glove", str(p), "--out", str(tmp_path / "ds"))
    assert code == 0, err
    run = json.loads((tmp_path / "ds" / "manifest.json").read_text())["runs"][-1]
    assert run["parameters"]["max_bad_fraction"] == 0.05 and run["summary"]["recording_info"][0]["layout"] == "cyberglove22"


def test_nan_and_inf_rows_quarantined(tmp_path):
    from handpipe.stages.glove.ingest import ingest_recording

    v = np.random.default_rng(3).normal(size=(200, 22))
    v[10, 3] = np.nan
    v[20, 0] = np.inf
    p = tmp_path / "r.csv"
    F.write_delimited(p, v, t=np.arange(200) * 0.01, names=list(L22.sensors))
    rec = F.read_delimited(p)
    res = ingest_recording(rec, layout=L22, calibration=None, mapping=load_mapping("default", L22),
                           subject="S1", session="1", trial="r")
    assert res.n_bad == 2 and len(res.glove) == 198
    q = dict(zip(res.quarantine.line, res.quarantine.reason))
    assert "nan in thumb_abduction" in q[12] and "inf in thumb_rotation" in q[22]   # header = line 1


def test_annotations_flag_interval_and_trials_files(run_cli, tmp_path):
    p = tmp_path / "in" / "take1.txt"
    p.parent.mkdir()
    F.write_graspdb(p, np.zeros((50, 23)), np.arange(50) * 0.02, START)
    iv = tmp_path / "phases.txt"
    F.write_graspdb_annotations(iv, [(1, 10, "rest"), (11, 50, "grasp")])
    code, out, err = run_cli("ingest", "glove", str(p), "--out", str(tmp_path / "a"), "--annotations", str(iv), "--subject", "P7")
    assert code == 0, err
    g = io.read_table(tmp_path / "a" / "glove").sort_values("frame")
    assert g.phase.iloc[0] == "rest" and g.phase.iloc[-1] == "grasp" and set(g.subject) == {"P7"}
    tr = tmp_path / "trials.csv"
    tr.write_text("trial,grasp,object,session\ntake1,circular_precision,egg,2\n")
    code, out, err = run_cli("ingest", "glove", str(p), "--out", str(tmp_path / "b"), "--annotations", str(tr))
    assert code == 0, err
    g = io.read_table(tmp_path / "b" / "glove")
    assert set(g.grasp) == {"circular_precision"} and set(g.object) == {"egg"} and set(g.session) == {"2"}
    code, out, err = run_cli("ingest", "glove", str(p), "--out", str(tmp_path / "c"), "--annotations", str(tmp_path / "nope.txt"))
    assert code == 1 and "--annotations" in err
    assert "overlap" not in err and "past the last frame" not in err   # the intervals above: within, disjoint
    # an interval past the recording's end (another recording's file?) and overlapping intervals: warnings
    F.write_graspdb_annotations(iv, [(1, 30, "rest"), (21, 60, "grasp"), (61, 500, "release")])
    code, out, err = run_cli("-q", "ingest", "glove", str(p), "--out", str(tmp_path / "d"), "--annotations", str(iv))
    assert code == 0, err
    assert f"{iv}: an interval ends at frame 500, past the last frame (50) of" in err
    assert f"{iv}: intervals 1-30 and 21-60 overlap: their shared frames take the label of the one listed later" in err
    g = io.read_table(tmp_path / "d" / "glove").sort_values("frame")
    assert g.phase.iloc[25] == "grasp"


def test_serial_capture_with_shadow_calibration(run_cli, shared_data, tmp_path):
    from handpipe.stages.glove.calibration import load_calibration

    yaml_cal = shared_data / "shadow-cyberglove-config" / "right_cyberglove.yaml"
    cal = load_calibration(yaml_cal, L22)
    raw = np.random.default_rng(12).integers(20, 230, (300, 22)).astype(np.uint8)
    F.write_serial_capture(tmp_path / "cap.raw", raw)
    ds = tmp_path / "ds"
    code, out, err = run_cli("ingest", "glove", str(tmp_path / "cap.raw"), "--out", str(ds), "--calibration", str(yaml_cal),
                             "--rate", "90", "--subject", "A")
    assert code == 0, err
    s = io.read_table(ds / "glove_sensors").sort_values("frame")
    np.testing.assert_allclose(s[list(L22.sensors)].to_numpy(), cal.apply(raw))
    assert s.t.iloc[-1] == pytest.approx(299 / 90)


def test_ninapro_mat_via_cli(run_cli, tmp_path):
    import scipy.io as sio

    rng = np.random.default_rng(13)
    g = rng.integers(30, 220, (400, 22)).astype(float)
    stim = np.repeat([0, 4, 0, 4], 100)[:, None]
    rep = np.repeat([0, 1, 0, 2], 100)[:, None]
    sio.savemat(tmp_path / "S3_E1_A1.mat", {"glove": g, "restimulus": stim, "rerepetition": rep})
    GainOffsetCalibration(L22.sensors, np.full(22, 0.01), np.full(22, 100.0)).save(tmp_path / "cal.json")
    ds = tmp_path / "ds"
    code, out, err = run_cli("ingest", "glove", str(tmp_path / "S3_E1_A1.mat"), "--out", str(ds),
                             "--calibration", str(tmp_path / "cal.json"), "--rate", "100", "--subject", "S3")
    assert code == 0, err
    gl = io.read_table(ds / "glove").sort_values("frame")
    assert gl.grasp.iloc[150] == "ninapro_4" and pd.isna(gl.grasp.iloc[0]) and gl.phase.iloc[350] == "movement_rep2"
    s = io.read_table(ds / "glove_sensors").sort_values("frame")
    np.testing.assert_allclose(s[list(L22.sensors)].to_numpy(), 0.01 * (g - 100.0))


@pytest.mark.parametrize("value", ["grasp", "", "Tasse mit Henkel ☕", None])
def test_constant_string_columns_equal_arrow_built_ones(value):
    """The per-chunk label columns are built from buffers (no cast): the same array Arrow builds from Python strings,
    valid, of Arrow's string type, and for a 0-row chunk too."""
    import pyarrow as pa

    from handpipe.schemas.arrays import const_string

    for m in (0, 1, 7, 1000):
        a = const_string(value, m)
        a.validate(full=True)
        assert a.type == pa.string()
        assert a.equals(pa.array([value] * m, type=pa.string()))


def test_part_hash_is_the_hash_of_the_file_written(tmp_path):
    """write_part streams the encoder's pages to the file and its hash: the digest it returns is the file's XXH3-128,
    computed independently from the bytes on disk, and the one the commit and `dataset check --deep` compute."""
    import pyarrow as pa
    import xxhash

    from handpipe.schemas import load_table_schema

    schema = load_table_schema("quarantine")
    rng = np.random.default_rng(3)
    t = pa.table({"source": ["f.txt"] * 500, "line": rng.integers(1, 10**6, 500), "reason": ["bad"] * 500,
                  "content": [f"x{i}" * (i % 9) for i in range(500)]})
    p = tmp_path / "part-00000.parquet"
    rows, digest = io.write_part(p, t, schema, digest=True)
    assert rows == 500
    assert digest == "xxh3-128:" + xxhash.xxh3_128(p.read_bytes()).hexdigest()
    assert digest == io.part_digest_file(p)
    assert io.read_table(p)["content"].tolist() == t.column("content").to_pylist()


def test_rate_median_is_numpys_without_numpy_ma(tmp_path):
    """The rate's median step is np.median's value (odd, even, NaN), and a large GraspDB file's chunk tasks
    (here --chunk-mb 0.1) run in a fresh interpreter without importing numpy.ma (np.median does on first use:
    0.17 s of a 1 M-frame `ingest glove --jobs 2` on 2 cores, where every worker process paid it)."""
    import subprocess
    import sys

    from handpipe.stages.glove.ingest import _median

    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 4, 101, 1000):
        x = rng.random(n)
        assert _median(x) == float(np.median(x))
    assert np.isnan(_median(np.array([1.0, np.nan, 3.0]))) and np.isnan(_median(np.array([])))
    n = 1500   # 354 kB: 4 chunks
    slots = np.zeros((n, 23))
    slots[:, L22.active_slots] = np.radians(20) * np.sin(np.linspace(0, 3, n))[:, None]
    src = tmp_path / "01_ex01-rad-001-grasp-su01.txt"
    F.write_graspdb(src, slots, np.arange(n) * 0.01, START)
    code = ("import sys\nfrom handpipe.pipeline import cli\n"
            f"rc = cli.main(['-q', 'ingest', 'glove', {str(src)!r}, '--out', {str(tmp_path / 'ds')!r}, '--chunk-mb', '0.1'])\n"
            "print(rc, 'numpy.ma' in sys.modules)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.stdout.split()[-2:] == ["0", "False"], p.stdout + p.stderr
    assert io.read_table(tmp_path / "ds" / "glove").t.iloc[1] == pytest.approx(0.01)


def test_finite_rows_dip_evidence_and_channel_fast_paths():
    """finite_slots keeps exactly the all-finite rows, also when a row's sum overflows (the fast path only
    settles the all-finite case); dip_evidence's DIP ranges are the columns' own min and max; the channel
    selection's blocked gather is the plain one."""
    from handpipe.stages.glove.formats import RawRecording
    from handpipe.stages.glove.ingest import _DIP_PIP_SLOTS, dip_evidence, finite_slots

    rng = np.random.default_rng(7)
    v = rng.normal(size=(5000, 23))
    rec = RawRecording.__new__(RawRecording)
    rec.values = v
    assert finite_slots(rec) is v                      # all finite: no copy
    v2 = v.copy()
    v2[3, :2] = 1e308                                  # finite, but the row sum overflows
    v2[7, 5] = np.nan
    v2[9, 0] = -np.inf
    rec.values = v2
    kept = finite_slots(rec)
    assert len(kept) == 4998 and np.isfinite(kept).all() and (kept[3, :2] == 1e308).all()
    ev = dip_evidence(v)
    for (lo, hi, _, _), (d, _) in zip(ev["pairs"], _DIP_PIP_SLOTS):
        assert (lo, hi) == (float(v[:, d].min()), float(v[:, d].max()))
    # the channel columns, gathered block by block into a column-major array: v[:, cols] exactly
    from handpipe.stages.glove.ingest import _columns_f

    cols = np.array(L22.active_slots)
    for rows in (0, 1, 4095, 4097, 5000):
        got = _columns_f(v[:rows], cols)
        assert got.flags["F_CONTIGUOUS"] and np.array_equal(got, v[:rows, cols])


def test_parts_compress_the_float_columns_that_compress(tmp_path):
    """A part's float columns: time stamps and constant values byte-stream-split + Snappy, full-precision values
    plain and uncompressed (Snappy saves nothing there and costs a third of the encode); all read back exactly."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from handpipe.schemas import load_table_schema

    schema = load_table_schema("glove")
    rng = np.random.default_rng(5)
    n = 20_000
    chans = [c.name for c in schema.columns if c.dtype == "float64" and c.name != "t"]
    cols = {c.name: (["a"] * n if c.dtype == "string" else np.arange(n) if c.dtype == "int64" else rng.normal(size=n))
            for c in schema.columns}
    cols.update({"t": np.arange(n) / 100.0, chans[1]: np.zeros(n), chans[2]: np.round(rng.normal(size=n), 1)})
    t = pa.table(cols)
    p = tmp_path / "part-00000.parquet"
    io.write_part(p, t, schema)
    rg = pq.ParquetFile(p).metadata.row_group(0)
    meta = {rg.column(i).path_in_schema: rg.column(i) for i in range(rg.num_columns)}
    assert meta[chans[0]].compression == "UNCOMPRESSED" and "PLAIN" in meta[chans[0]].encodings
    for c in ("t", chans[1], chans[2]):
        assert meta[c].compression == "SNAPPY" and "BYTE_STREAM_SPLIT" in meta[c].encodings, c
        assert meta[c].total_compressed_size < 0.8 * n * 8, c
    back = pq.read_table(p)
    for c in ("t", *chans):
        assert np.array_equal(back.column(c).to_numpy(), np.asarray(cols[c])), c


# --------------------------------------------------------------------------- damaged lines that used to hide or fail a file
def _graspdb_lines(tmp_path, n=200):
    """A clean fixed-width GraspDB recording's bytes, split into lines (without line ends)."""
    rng = np.random.default_rng(3)
    slots = np.zeros((n, 23))
    slots[:, L22.active_slots] = np.radians(30) * np.sin(np.linspace(0, 3, n))[:, None] * rng.uniform(0.2, 1, 22)
    p = tmp_path / "_tmp.txt"
    F.write_graspdb(p, slots, np.arange(n) * 0.016, START)
    lines = p.read_bytes().split(b"\n")[:-1]
    p.unlink()
    return lines


def test_undecodable_bytes_quarantine_the_line_not_skip_the_file(run_cli, tmp_path):
    """One non-UTF-8 byte sequence on line 4: the file is still recognised as GraspDB (alone or in a folder) and
    only that line is quarantined; before, a folder ingest dropped the whole file with a -v-only note."""
    lines = _graspdb_lines(tmp_path)
    (tmp_path / "mix").mkdir()
    bad = bytearray(b"\n".join(lines) + b"\n")
    off = sum(len(ln) + 1 for ln in lines[:3]) + 30   # inside line 4's first angle
    bad[off:off + 3] = b"\xff\xfe\x80"
    (tmp_path / "mix" / "01_ex01-rad-001-grasp-su01.txt").write_bytes(bytes(bad))
    (tmp_path / "mix" / "02_ex01-rad-002-grasp-su01.txt").write_bytes(b"\n".join(lines) + b"\n")
    assert F.detect_format(tmp_path / "mix" / "01_ex01-rad-001-grasp-su01.txt") == "graspdb"
    for args in (["mix"], ["mix/01_ex01-rad-001-grasp-su01.txt"]):
        ds = tmp_path / f"ds{len(args[0])}"
        code, out, err = run_cli("-q", "ingest", "glove", *[str(tmp_path / a) for a in args], "--out", str(ds), "--max-bad-fraction", "0.1")
        assert code == 0, err
        q = pd.read_parquet(ds / "quarantine" / "glove.parquet")
        assert list(q.line) == [4] and q.source.iloc[0].endswith("01_ex01-rad-001-grasp-su01.txt"), q
        assert len(io.read_table(ds / "glove")) == (2 if args == ["mix"] else 1) * 200 - 1


def test_unrecognised_file_in_a_folder_is_a_warning_even_quiet(run_cli, tmp_path):
    lines = _graspdb_lines(tmp_path)
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "01_ex01-rad-001-grasp-su01.txt").write_bytes(b"\n".join(lines) + b"\n")
    (tmp_path / "in" / "notes.txt").write_text("measured on monday\nglove felt loose\n")
    code, out, err = run_cli("-q", "ingest", "glove", str(tmp_path / "in"), "--out", str(tmp_path / "ds"))
    assert code == 0, err
    assert "warning:" in err and "skipped" in err and "notes.txt" in err and "--format" in err, err


@pytest.mark.parametrize("first", [b"xx", "truncated"])
def test_bad_first_graspdb_line_is_quarantined(run_cli, tmp_path, first):
    """A damaged FIRST line used to decide the format / channel count of the whole file (found 1 channels,
    exit 1); now it is quarantined like the same line mid-file, alone and in a folder."""
    lines = _graspdb_lines(tmp_path)
    lines[0] = lines[0][:120] if first == "truncated" else first
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "01_ex01-rad-001-grasp-su01.txt").write_bytes(b"\n".join(lines) + b"\n")
    (tmp_path / "in" / "02_ex01-rad-002-grasp-su01.txt").write_bytes(b"\n".join(_graspdb_lines(tmp_path)) + b"\n")
    for target in ("in", "in/01_ex01-rad-001-grasp-su01.txt"):
        ds = tmp_path / ("ds_" + target.replace("/", "_"))
        code, out, err = run_cli("ingest", "glove", str(tmp_path / target), "--out", str(ds), "--max-bad-fraction", "0.1")
        assert code == 0, err
        q = pd.read_parquet(ds / "quarantine" / "glove.parquet")
        assert list(q.line) == [1] and "expected 30" in q.reason.iloc[0], q
        g = io.read_table(ds / "glove")
        assert len(g[g.trial == "01_ex01-rad-001-grasp-su01"]) == 199


def test_bad_first_csv_line_is_quarantined_not_a_header(run_cli, tmp_path):
    """Delimited text: the field count comes from the majority of the first lines, not the first one."""
    v = np.radians(20) * np.sin(np.linspace(0, 3, 100))[:, None] * np.linspace(0.2, 1, 22)
    F.write_delimited(tmp_path / "r.csv", v, t=np.arange(100) * 0.01)
    good = (tmp_path / "r.csv").read_bytes().split(b"\n")
    for i, first in enumerate((b"xx", good[0][:40])):
        p = tmp_path / f"r{i}.csv"
        p.write_bytes(b"\n".join([first] + good[1:]))
        rec = F.read_delimited(p, time_column=0)
        assert rec.values.shape == (99, 22) and [b.line for b in rec.bad] == [1], rec.bad
    # a file without any consistent field count fails naming a line
    rows = [",".join(["0.1"] * (18 + i % 7)) for i in range(30)]
    (tmp_path / "ragged.csv").write_text("\n".join(rows) + "\n")
    with pytest.raises(InputError, match=r"ragged\.csv:1: expected .*field"):
        F.read_delimited(tmp_path / "ragged.csv", rate=100)


# --------------------------------------------------------------------------- values no hand can reach, units that look wrong
def _csv_recording(path, scale=1.0, t_scale=1.0, big_row=None, n=300):
    v = np.radians(60) * np.sin(np.linspace(0, 3, n))[:, None] * np.linspace(0.2, 1, 22)
    if big_row is not None:
        v[big_row, 3] = 1e308
    F.write_delimited(path, v * scale, t=np.arange(n) * 0.025 * t_scale, names=list(L22.sensors))


def test_unreachable_angle_is_quarantined(run_cli, tmp_path):
    _csv_recording(tmp_path / "r.csv", big_row=7)
    code, out, err = run_cli("ingest", "glove", str(tmp_path / "r.csv"), "--out", str(tmp_path / "ds"))
    assert code == 0, err
    q = pd.read_parquet(tmp_path / "ds" / "quarantine" / "glove.parquet")
    assert list(q.line) == [9] and "2π" in q.reason.iloc[0] and "1e+308" in q.reason.iloc[0], q.reason.tolist()
    g = io.read_table(tmp_path / "ds" / "glove")
    assert len(g) == 299 and float(g[list(HUMAN24_JOINTS)].abs().max().max()) < 2 * np.pi
    assert "warning" not in err   # one damaged value is no sign of other units


def test_degrees_and_millisecond_files_warn(run_cli, tmp_path):
    _csv_recording(tmp_path / "deg.csv", scale=180 / np.pi)
    code, out, err = run_cli("-q", "ingest", "glove", str(tmp_path / "deg.csv"), "--out", str(tmp_path / "d1"))
    assert code != 0 and "look like degrees" in err and "--units deg" in err, err
    code, out, err = run_cli("-q", "ingest", "glove", str(tmp_path / "deg.csv"), "--out", str(tmp_path / "d2"), "--units", "deg")
    assert code == 0 and "warning" not in err and len(io.read_table(tmp_path / "d2" / "glove")) == 300, err
    _csv_recording(tmp_path / "ms.csv", t_scale=1000)
    code, out, err = run_cli("-q", "ingest", "glove", str(tmp_path / "ms.csv"), "--out", str(tmp_path / "m1"))
    assert code == 0 and "looks like milliseconds" in err and "--time-units ms" in err, err
    code, out, err = run_cli("-q", "ingest", "glove", str(tmp_path / "ms.csv"), "--out", str(tmp_path / "m2"), "--time-units", "ms")
    assert code == 0 and "warning" not in err, err
    g = io.read_table(tmp_path / "m2" / "glove")
    assert g.t.max() == pytest.approx(299 * 0.025)
