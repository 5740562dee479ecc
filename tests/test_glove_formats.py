"""Glove recording formats: writer -> reader round trips, the fixed-width fast path and its fallback, real files."""
from __future__ import annotations

from datetime import datetime

import numpy as np
import pytest

from handpipe.pipeline.errors import InputError
from handpipe.stages.glove import formats as F

START = datetime(2014, 11, 28, 8, 33, 9, 901000)


def _angles(n, seed=0):
    rng = np.random.default_rng(seed)
    v = np.round(rng.uniform(-3, 3, (n, 23)), 5)
    v[0, :3] = [-0.0, 9.99999, -9.99999]
    v[1, :2] = [0.000004, -0.000004]  # round to (-)0.00000
    return v


def test_graspdb_roundtrip_fast_path(tmp_path):
    v = _angles(5000)
    t = np.cumsum(np.where(np.arange(5000) % 2, 0.015, 0.016)) - 0.016
    p = tmp_path / "01_ex01-rad-002-grasp-su01.txt"
    F.write_graspdb(p, v, t, START, switch=1)
    raw = p.read_bytes()
    assert len(raw) == 5000 * 236 and raw.startswith(b"2014 11 28 08 33 09.90100 1 ")
    rec = F.read_graspdb(p)
    assert rec.n == 5000 and rec.n_rows == 5000 and not rec.bad and rec.units == "rad"
    np.testing.assert_allclose(rec.values, np.round(v, 5), atol=0, rtol=0)
    np.testing.assert_allclose(rec.t, np.round(t, 5), atol=1e-9)
    assert rec.meta["start_datetime"] == "2014-11-28T08:33:09.901000"
    assert np.array_equal(rec.frame, np.arange(5000)) and rec.line[0] == 1
    # same values as a general tokenizer
    ref = np.loadtxt(p)
    np.testing.assert_array_equal(rec.values, ref[:, 7:])


def test_graspdb_streams_in_small_blocks_identically(tmp_path):
    v = _angles(3001, 1)
    p = tmp_path / "x.txt"
    F.write_graspdb(p, v, np.arange(3001) * 0.016, START)
    full = F.read_graspdb(p)
    small = F.read_graspdb(p, chunk_bytes=236 * 7 + 11, threads=1)
    np.testing.assert_array_equal(full.values, small.values)
    np.testing.assert_array_equal(full.t, small.t)
    chunks = list(F.iter_graspdb(p, chunk_bytes=236 * 100))
    assert len(chunks) == 31 and sum(c.n_rows for c in chunks) == 3001


def test_graspdb_fallback_reports_file_line(tmp_path):
    v = _angles(300, 2)
    p = tmp_path / "y.txt"
    F.write_graspdb(p, v, np.arange(300) * 0.016, START)
    lines = p.read_bytes().split(b"\n")
    good_wide = lines[10].replace(b" -", b"-", 0)
    # line 11: a wider but valid value (12.5 rad breaks the fixed width: general tokenizer)
    toks = lines[10].split()
    toks[7] = b"12.50000"
    lines[10] = b" ".join(toks)
    lines[20] = b" ".join(lines[20].split()[:-1])                      # line 21: 29 fields
    lines[30] = lines[30][:100] + b"x" + lines[30][101:]                 # line 31: non-numeric
    lines[40] = lines[40][:200] + b"nan0.000" + lines[40][208:]          # line 41: NaN text
    lines.insert(50, b"# a comment line")                               # line 51: not data
    p.write_bytes(b"\n".join(lines))
    rec = F.read_graspdb(p)
    assert good_wide  # (silence linters)
    bad = {b.line: b.reason for b in rec.bad}
    assert set(bad) == {21, 31, 41}, bad
    assert "expected 30 space-separated fields" in bad[21] and "found 29" in bad[21]
    assert "expected a number" in bad[31] or "expected" in bad[31]
    assert rec.n == 297 and rec.n_rows == 300
    i = int(np.flatnonzero(rec.line == 11)[0])
    assert rec.values[i, 0] == 12.5
    # data-row index skips the comment line; line numbers count it
    assert rec.frame[-1] == 299 and rec.line[-1] == 301


@pytest.mark.parametrize("eol", [b"\r\n", b"\r"])
def test_graspdb_line_endings(tmp_path, eol):
    v = _angles(50, 3)
    p = tmp_path / "z.txt"
    F.write_graspdb(p, v, np.arange(50) * 0.02, START)
    ref = F.read_graspdb(p)
    p.write_bytes(p.read_bytes().replace(b"\n", eol))
    rec = F.read_graspdb(p)
    assert not rec.bad
    np.testing.assert_array_equal(rec.values, ref.values)
    np.testing.assert_allclose(rec.t, ref.t)


def test_graspdb_empty_file_fails(tmp_path):
    p = tmp_path / "e.txt"
    p.write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        F.read_graspdb(p)


def test_annotations_roundtrip(tmp_path):
    iv = [(1, 24, ".rest"), (25, 81, "reach-overopen-closing"), (165, 233, "retract-opening")]
    p = tmp_path / "a_annot-.txt"
    F.write_graspdb_annotations(p, iv)
    assert F.read_graspdb_annotations(p) == iv
    p.write_text("# interval annotation\n 5 3 x\n")
    with pytest.raises(InputError, match=r"a_annot-.txt:2: expected 1 <= start <= end"):
        F.read_graspdb_annotations(p)


def test_serial_roundtrip_truncated_and_corrupt(tmp_path):
    rng = np.random.default_rng(4)
    raw = rng.integers(1, 256, (1000, 22)).astype(np.uint8)
    p = tmp_path / "cap.raw"
    F.write_serial_capture(p, raw)
    assert F.detect_format(p) == "serial"
    rec = F.read_serial_capture(p)
    assert rec.units == "raw" and np.array_equal(rec.values, raw) and not rec.bad
    b = bytearray(p.read_bytes())
    del b[24 * 10 + 5]            # record 11 loses a byte
    b += b"G\x05\x06"             # truncated record at the end
    p.write_bytes(bytes(b))
    rec = F.read_serial_capture(p, chunk_records=64) if False else F.read_serial_capture(p)
    lines = [x.line for x in rec.bad]
    assert lines == [11, 1001], [x.reason for x in rec.bad]
    assert "truncated" in rec.bad[1].reason
    assert np.array_equal(rec.values[:10], raw[:10]) and np.array_equal(rec.values[10:], raw[11:])
    assert rec.n_rows == 1001


@pytest.mark.parametrize("chunk", [1 << 16, 7])
def test_serial_adjacent_corrupt_records_keep_later_indices(tmp_path, chunk):
    """Two adjacent corrupt records are two quarantined records: later frames keep their glove-clock index."""
    raw = np.random.default_rng(8).integers(1, 256, (500, 22)).astype(np.uint8)
    p = tmp_path / "cap2.raw"
    F.write_serial_capture(p, raw)
    b = bytearray(p.read_bytes())
    R = 24
    for r in (20, 21):            # records 21 and 22 (1-based): echo bytes and NULs destroyed
        b[r * R] = 0x7F
        b[r * R + R - 1] = 0x55
    b[300 * R + 7] = 0            # record 301 loses its end: NUL moved, one byte dropped ...
    del b[300 * R + R - 1]
    b[301 * R - 1 + 0] = 0x7F     # ... and the next record (302, now one byte earlier) is corrupt too
    p.write_bytes(bytes(b))
    rec = list(F.iter_serial(p, 22, chunk_records=chunk))
    bad = [x for c in rec for x in c[2]]
    assert [x.line for x in bad] == [21, 22, 301, 302], [(x.line, x.reason) for x in bad]
    assert "byte offset 480," in bad[0].reason and "byte offset 504," in bad[1].reason
    r = F.read_serial_capture(p, rate=100.0)
    assert r.n_rows == 500 and len(r.bad) == 4
    keep = np.setdiff1d(np.arange(500), [20, 21, 300, 301])
    assert np.array_equal(r.frame, keep) and np.array_equal(r.line, keep + 1)
    assert np.array_equal(r.values, raw[keep])


def test_serial_18_sensors_streaming(tmp_path):
    raw = np.random.default_rng(5).integers(1, 256, (5000, 18)).astype(np.uint8)
    p = tmp_path / "c18.bin"
    F.write_serial_capture(p, raw, echo=b"S")
    assert F.detect_serial(p) == 18
    parts = list(F.iter_serial(p, 18, chunk_records=333))
    assert np.array_equal(np.concatenate([x[0] for x in parts]), raw)


def test_delimited_variants(tmp_path):
    rng = np.random.default_rng(6)
    v = np.round(rng.normal(size=(40, 22)), 6)
    t = np.arange(40) * 0.01 + 3.0
    names = [f"c{i}" for i in range(22)]
    for delim, eol in ((",", "\n"), ("\t", "\r\n"), (";", "\r"), (" ", "\n")):
        p = tmp_path / "r.csv"
        F.write_delimited(p, v, t=t, names=names, delimiter=delim, line_end=eol, comment="made by a test")
        rec = F.read_delimited(p)
        assert not rec.bad and rec.channel_names == names
        np.testing.assert_allclose(rec.values, v, atol=1e-9)
        np.testing.assert_allclose(rec.t, t, atol=1e-9)
    # headerless, rate, bad rows
    p = tmp_path / "h.txt"
    F.write_delimited(p, v, delimiter=",")
    lines = p.read_text().splitlines()
    lines[5] = lines[5] + ",1.0"
    lines[7] = lines[7].replace(lines[7].split(",")[3], "abc", 1)
    p.write_text("\n".join(lines) + "\n")
    rec = F.read_delimited(p, rate=100.0)
    assert rec.t is None and rec.meta["rate_hz"] == 100.0
    assert [(b.line, b.reason.split(",")[0]) for b in rec.bad] == [(6, "expected 22 fields"), (8, "expected a number in column 4")]
    assert rec.n == 38 and list(rec.frame[:6]) == [0, 1, 2, 3, 4, 6]


def test_mat_v5_and_hdf5(tmp_path):
    import h5py
    import scipy.io as sio

    rng = np.random.default_rng(7)
    x3 = rng.normal(size=(100, 23, 3))
    cells = np.empty((2, 2), dtype=object)
    tcells = np.empty((2, 2), dtype=object)
    for i, j in np.ndindex(2, 2):
        cells[i, j] = rng.normal(size=(10 + i + j, 23))
        tcells[i, j] = (4.0 + np.arange(10 + i + j) * 0.03)[:, None]
    sio.savemat(tmp_path / "X_R2G_bySubject.mat", {"X_R2G_bySubject": x3})
    sio.savemat(tmp_path / "X_cells.mat", {"X_cells": cells})
    sio.savemat(tmp_path / "t_cells.mat", {"t_cells": tcells})
    recs = F.read_mat(tmp_path / "X_R2G_bySubject.mat", "X_R2G_bySubject")
    assert [r.meta["subject"] for r in recs] == ["1", "2", "3"]
    np.testing.assert_array_equal(recs[1].values, x3[:, :, 1])
    recs = F.read_mat(tmp_path / "X_cells.mat", "X_cells")
    assert len(recs) == 4 and recs[3].n == 12 and recs[3].meta["trial_suffix"] == "_c2"
    np.testing.assert_allclose(recs[3].t, tcells[1, 1].ravel())
    with pytest.raises(InputError, match="variables"):
        F.read_mat(tmp_path / "X_cells.mat", "nope")
    # NinaPro-style
    g = rng.integers(0, 255, (50, 22)).astype(float)
    stim = np.repeat([0, 3, 0, 5, 0], 10)[:, None]
    rep = np.repeat([0, 1, 0, 1, 0], 10)[:, None]
    sio.savemat(tmp_path / "S1_E2_A1.mat", {"glove": g, "restimulus": stim, "rerepetition": rep})
    (r,) = F.read_mat(tmp_path / "S1_E2_A1.mat")
    assert r.units == "raw" and r.labels["grasp"][15] == "ninapro_3" and r.labels["grasp"][0] is None
    assert r.labels["phase"][35] == "movement_rep1" and r.labels["phase"][0] == "rest"
    # MATLAB v7.3 = HDF5, arrays stored transposed
    with h5py.File(tmp_path / "v73.mat", "w") as h:
        h["X"] = x3[:, :, 0].T
    (r,) = F.read_mat(tmp_path / "v73.mat", "X")
    np.testing.assert_array_equal(r.values, x3[:, :, 0])


GRASPDB_FILES = {  # file -> frames (lines in the file)
    "00_calib-rad-su01.txt": 6674,
    "01_ex01-rad-002-grasp-su01.txt": 231,
    "02_i_r_ex02-rad-021-grasp-su01.txt": 2131,
    "04_ex01-rad-045-grasp-su03.txt": 276,
    "10_ex01-rad-003-grasp-su04.txt": 1145,
}


def test_real_graspdb14_files(shared_data):
    from handpipe.stages.glove.ingest import auto_layout

    d = shared_data / "graspdb14"
    recs = [f for f in sorted(d.glob("*.txt")) if F.detect_format(f) == "graspdb"]
    assert {f.name for f in recs} == set(GRASPDB_FILES)
    for f in recs:
        rec = F.read_graspdb(f)
        ref = np.loadtxt(f)
        assert rec.n == GRASPDB_FILES[f.name] == len(ref) and not rec.bad
        np.testing.assert_array_equal(rec.values, ref[:, 7:])
        # 62.5 Hz nominal (16 ms median step); the files drop frames, so the mean rate is ~60 Hz
        assert 1 / np.median(np.diff(rec.t)) == pytest.approx(62.5, rel=1e-6)
        assert 59.0 < (rec.n - 1) / rec.t[-1] < 61.0
        assert auto_layout(rec).name == "cyberglove18"  # DIP slots are functions of PIP: an 18-sensor glove
    assert F.detect_format(d / "01_11_ex03-rad-004-grasp-su04_annot-.txt") is None
    iv = F.read_graspdb_annotations(d / "01_11_ex03-rad-004-grasp-su04_annot-.txt")
    assert iv[0] == (1, 24, ".rest") and iv[-1] == (234, 282, ".rest")


def test_real_west_hogan_matrices(shared_data):
    d = shared_data / "west-hogan-synergies"
    recs = F.read_mat(d / "X_R2G_bySubject.mat", "X_R2G_bySubject")
    assert len(recs) == 7 and all(r.n == 4000 and r.values.shape[1] == 23 for r in recs)
    recs = F.read_mat(d / "X_Manipulation_bySubject.mat", "X_Manipulation_bySubject")
    assert len(recs) == 7 and recs[0].n == 5000
    recs = F.read_mat(d / "X_R2G_SUBJECTbyOBJECT_raw.mat", "X_R2G_SUBJECTbyOBJECT")
    # the expected split, from the files themselves: each subject x object cell holds repetitions back to
    # back, and the sibling time cell restarts its clock at each new repetition
    import scipy.io as sio

    cells = sio.loadmat(d / "X_R2G_SUBJECTbyOBJECT_raw.mat")["X_R2G_SUBJECTbyOBJECT"]
    clocks = sio.loadmat(d / "t_R2G_SUBJECTbyOBJECT_raw.mat")["t_R2G_SUBJECTbyOBJECT"]
    reps = [1 + int((np.diff(t.ravel()) < 0).sum()) for t in clocks.ravel()]
    assert cells.shape == (7, 5) and len(recs) == sum(reps) == 35 * 4  # 7 subjects x 5 objects x 4 repetitions
    first = [r for r in recs if r.meta["subject"] == "1" and r.meta["trial_suffix"].startswith("_c1_")]
    assert len(first) == reps[0] and sum(r.n for r in first) == len(cells[0, 0]) == 1506
    np.testing.assert_array_equal(np.vstack([r.values for r in first]), cells[0, 0])
    # timestamps come from the sibling t_R2G_SUBJECTbyOBJECT_raw.mat (~31 Hz)
    assert recs[0].t is not None and 25 < 1 / np.median(np.diff(recs[0].t)) < 45 and np.all(np.diff(recs[0].t) >= 0)


def test_graspdb_short_general_lines_beyond_size_estimate(tmp_path):
    # a file of many short (but valid) lines: more lines than size / 234 -> unsized fallback
    p = tmp_path / "short.txt"
    line = "2014 11 28 08 33 09.9 1 " + " ".join(["0.1"] * 23) + "\n"
    p.write_text(line * 50)
    rec = F.read_graspdb(p)
    assert rec.n == 50 and not rec.bad and np.all(rec.values == 0.1)


def test_every_west_hogan_x_matrix_reads(shared_data):
    d = shared_data / "west-hogan-synergies"
    for f in sorted(d.glob("X_*.mat")):
        (var,) = [k for k in F.list_mat_variables(f)]
        recs = F.read_mat(f, var)
        assert recs and all(r.values.shape[1] == 23 and np.isfinite(r.values).all() for r in recs), f.name


def test_fixed_width_check_catches_every_bad_byte(tmp_path):
    """Any non-digit byte in any digit position of any field sends the line to the general path."""
    v = _angles(64, 8)
    p = tmp_path / "w.txt"
    F.write_graspdb(p, v, np.arange(64) * 0.01, START)
    raw = bytearray(p.read_bytes())
    rng = np.random.default_rng(9)
    digit_cols = [27 + 9 * k + o for k in range(23) for o in (2, 4, 5, 6, 7, 8)]
    bad_lines = {}
    for line in range(0, 64, 2):
        col = int(rng.choice(digit_cols))
        byte = int(rng.choice([0x00, 0x2F, 0x3A, 0x41, 0x7F, 0x80, 0xBA, 0xFF]))  # (a space would just split the field)
        raw[line * 236 + col] = byte
        bad_lines[line + 1] = (col, byte)
    p.write_bytes(bytes(raw))
    rec = F.read_graspdb(p)
    got_bad = {b.line for b in rec.bad}
    assert got_bad == set(bad_lines), sorted(set(bad_lines) ^ got_bad)
    good = np.setdiff1d(np.arange(64), np.array(sorted(bad_lines)) - 1)
    np.testing.assert_array_equal(rec.values, np.round(v, 5)[good])


def test_fixed_width_head_checks(tmp_path):
    v = _angles(20, 10)
    p = tmp_path / "h.txt"
    F.write_graspdb(p, v, np.arange(20) * 0.01, START)
    raw = bytearray(p.read_bytes())
    raw[2 * 236 + 6] = ord("x")        # line 3: month "1x"
    raw[4 * 236 + 19] = ord(",")       # line 5: seconds "09,90100"
    raw[6 * 236 + 5:6 * 236 + 7] = b"13"  # line 7: month 13
    raw[8 * 236 + 26] = ord("a")       # line 9: switch
    p.write_bytes(bytes(raw))
    rec = F.read_graspdb(p)
    reasons = {b.line: b.reason for b in rec.bad}
    assert set(reasons) == {3, 5, 7, 9}, reasons
    assert "date and time" in reasons[3] and "valid date" in reasons[7] and "switch" in reasons[9]
    assert rec.n == 16


def test_detect_format(tmp_path):
    (tmp_path / "notes.txt").write_text("measured on monday\nglove felt loose\n")
    assert F.detect_format(tmp_path / "notes.txt") is None
    F.write_delimited(tmp_path / "r.csv", np.zeros((3, 22)), t=np.arange(3.0), names=[f"s{i}" for i in range(22)])
    assert F.detect_format(tmp_path / "r.csv") == "csv"
    F.write_graspdb(tmp_path / "g.txt", np.zeros((3, 23)), np.arange(3.0), START)
    assert F.detect_format(tmp_path / "g.txt") == "graspdb"


def test_graspdb_other_writer_number_format_bulk_path(tmp_path):
    """A GraspDB-like file written with another number format (not fixed-width) parses in bulk, with the same values."""
    v = np.round(np.random.default_rng(11).uniform(-12, 12, (3000, 23)), 6)
    t = np.arange(3000) * 0.016
    lines = []
    for i in range(3000):
        sec = 9.901 + t[i]
        lines.append(f"2014 11 28 08 {33 + int(sec // 60):02d} {sec % 60:.5f} 1 " + " ".join(f"{x:.6f}" for x in v[i]))
    p = tmp_path / "other.txt"
    p.write_text("\n".join(lines) + "\n")
    rec = F.read_graspdb(p)
    assert rec.n == 3000 and not rec.bad
    np.testing.assert_array_equal(rec.values, v)
    np.testing.assert_allclose(rec.t, t, atol=1e-5)
    # one broken line among them is still reported with its line number
    lines[1234] = lines[1234].replace(" 1 ", " x ", 1)
    p.write_text("\n".join(lines) + "\n")
    rec = F.read_graspdb(p)
    assert [b.line for b in rec.bad] == [1235] and rec.n == 2999


@pytest.mark.parametrize("threads", [1, 2])
def test_graspdb_line_longer_than_block_grows_buffer(tmp_path, threads):
    """A line longer than the read block (here a 300 kB comment) grows the buffer; the lines around it still decode."""
    v = _angles(400, 12)
    p = tmp_path / "long.txt"
    F.write_graspdb(p, v, np.arange(400) * 0.01, START)
    raw = p.read_bytes()
    p.write_bytes(raw[:50 * 236] + b"# " + b"x" * 300_000 + b"\n" + raw[50 * 236:])
    ref = F.read_graspdb(p, threads=1)
    rec = F.read_graspdb(p, chunk_bytes=1000, threads=threads)
    assert rec.n == ref.n == 400 and not rec.bad
    np.testing.assert_array_equal(rec.values, ref.values)
    np.testing.assert_array_equal(rec.line, np.r_[1:51, 52:402])
