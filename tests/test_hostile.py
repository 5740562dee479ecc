"""Hostile input: every text/binary parser parses or raises the project's one-line error, never another exception.

Property tests (hypothesis) mutate small valid files byte by byte (flips, cuts, insertions) and feed random
text; the named cases are the ones a careful user tried (issue 13). Every failure must be a HandpipeError
or SchemaError (the CLI prints those as one line), say something, and write nothing.
"""
from __future__ import annotations

import json
import os
import struct
import tempfile
import zlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from handpipe.pipeline.errors import HandpipeError
from handpipe.schemas import SchemaError

REPO = Path(__file__).resolve().parents[1]
ONE_LINE = (HandpipeError, SchemaError)
COUNTS = {"tried": 0, "one_line": 0}
SETTINGS = settings(max_examples=int(os.environ.get("HANDPIPE_HYPOTHESIS_EXAMPLES", "40")), deadline=None, derandomize="HANDPIPE_HYPOTHESIS_EXAMPLES" not in os.environ, suppress_health_check=[HealthCheck.too_slow], database=None)


def parses_or_one_line(fn, *args, **kw):
    """Call a parser; a failure must be the project's one-line error (returned), anything else fails the test."""
    COUNTS["tried"] += 1
    try:
        fn(*args, **kw)
    except ONE_LINE as e:
        msg = " ".join(str(e).split())
        assert msg, f"{type(e).__name__} with an empty message"
        COUNTS["one_line"] += 1
        return msg
    COUNTS["one_line"] += 1   # parsed: also fine
    return None


@st.composite
def mutated(draw, seed: bytes):
    """``seed`` with a few random byte flips, a cut, or inserted bytes."""
    b = bytearray(seed)
    for _ in range(draw(st.integers(0, 4))):
        kind = draw(st.sampled_from(["flip", "cut", "insert", "dup"]))
        if not b:
            break
        i = draw(st.integers(0, len(b) - 1))
        if kind == "flip":
            b[i] = draw(st.integers(0, 255))
        elif kind == "cut":
            b = b[:i]
        elif kind == "insert":
            b[i:i] = draw(st.binary(min_size=1, max_size=8))
        else:
            j = draw(st.integers(i, min(len(b), i + 40)))
            b[j:j] = b[i:j]
    return bytes(b)


# hypothesis runs each example outside pytest's tmp_path; one directory for all, removed when the run ends
_ROOT = tempfile.TemporaryDirectory(prefix="hostile-")


def _write(data: bytes, name: str) -> Path:
    d = Path(tempfile.mkdtemp(dir=_ROOT.name))
    p = d / name
    p.write_bytes(data)
    return p


# ---------------------------------------------------------------------------------------------- seeds
GRASPDB = b"".join(
    f"2026 03 02 09 00 {5 + 0.025 * i:08.5f} 1 ".encode() + b" ".join(f"{0.1 + 0.01 * (i + k):8.5f}".encode() for k in range(22)) + b" \n"
    for i in range(6))
CSV = b"t,s1,s2,s3\n0.0,0.1,0.2,0.3\n0.01,0.11,0.21,0.31\n0.02,0.12,0.22,0.32\n"
SERIAL = bytes(b"G" + bytes(range(40, 62)) + b"\x00") * 6
URDF = b"""<robot name="r">
 <link name="palm"/><link name="a"/><link name="b"/><link name="tip"/>
 <joint name="j1" type="revolute"><parent link="palm"/><child link="a"/><origin xyz="0 0.05 0"/><axis xyz="1 0 0"/><limit lower="0" upper="1.5"/></joint>
 <joint name="j2" type="revolute"><parent link="a"/><child link="b"/><origin xyz="0 0.04 0"/><axis xyz="1 0 0"/><limit lower="0" upper="1.5"/></joint>
 <joint name="j3" type="fixed"><parent link="b"/><child link="tip"/><origin xyz="0 0.03 0"/></joint>
</robot>
"""
INTR_JSON = json.dumps({"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480, "depth_scale": 1000.0}).encode()
INTR_ROS = b"image_width: 640\nimage_height: 480\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [525.0, 0.0, 319.5, 0.0, 525.0, 239.5, 0.0, 0.0, 1.0]\n"


def _png(w=4, h=3, depth=8, ctype=2, data=None) -> bytes:
    ch = {0: 1, 2: 3}[ctype]
    raw = data if data is not None else b"".join(b"\x01" + bytes(range(w * ch * depth // 8)) for _ in range(h))

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, ctype, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


# ---------------------------------------------------------------------------------------------- properties
@SETTINGS
@given(mutated(GRASPDB))
def test_graspdb_parses_or_one_line(data):
    from handpipe.stages.glove import formats as fmt
    parses_or_one_line(fmt.read_graspdb, _write(data, "x-rad-001-su01.txt"), threads=1)


@SETTINGS
@given(mutated(CSV))
def test_delimited_parses_or_one_line(data):
    from handpipe.stages.glove import formats as fmt
    parses_or_one_line(fmt.read_delimited, _write(data, "rec.csv"), rate=None, time_column=None, units="rad")


@SETTINGS
@given(mutated(SERIAL), st.sampled_from([None, 22, 18]))
def test_serial_parses_or_one_line(data, n):
    from handpipe.stages.glove import formats as fmt
    parses_or_one_line(fmt.read_serial_capture, _write(data, "rec.raw"), n, rate=100.0)


@SETTINGS
@given(st.sampled_from(["text", "cells", "struct", "bool", "empty", "3d", "nan"]), st.integers(0, 3))
def test_mat_parses_or_one_line(kind, n):
    import scipy.io as sio

    from handpipe.stages.glove import formats as fmt
    v = {"text": np.array(["a" * (n + 1), "b" * (n + 1)]), "cells": np.array([["x", 1]], dtype=object),
         "struct": {"a": np.ones((2, 2))}, "bool": np.ones((3, 2), bool), "empty": np.zeros((0, n)),
         "3d": np.ones((2, n + 1, 2)), "nan": np.full((3, 22), np.nan)}[kind]
    p = _write(b"", "x.mat")
    sio.savemat(p, {"glove": v, "frequency": np.array(["fast"]) if n == 2 else np.array([100.0])})
    parses_or_one_line(fmt.read_mat, p)
    parses_or_one_line(fmt.read_mat, p, "glove")


@SETTINGS
@given(st.binary(max_size=200))
def test_mat_garbage_one_line(data):
    from handpipe.stages.glove import formats as fmt
    parses_or_one_line(fmt.read_mat, _write(b"MATLAB 5.0 MAT-file" + data, "x.mat"))


@SETTINGS
@given(st.one_of(mutated(INTR_JSON), mutated(INTR_ROS)), st.sampled_from([".json", ".yaml"]))
def test_intrinsics_parse_or_one_line(data, suffix):
    from handpipe.stages.rgbd.intrinsics import load_intrinsics
    parses_or_one_line(load_intrinsics, _write(data, "intrinsics" + suffix))


@SETTINGS
@given(st.dictionaries(st.sampled_from(["fx", "fy", "cx", "cy", "width", "height", "depth_scale", "intrinsic_matrix"]),
                       st.one_of(st.none(), st.booleans(), st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**20, 10**20),
                                 st.text(max_size=5), st.lists(st.floats(), max_size=10))))
def test_intrinsics_values_parse_or_one_line(d):
    from handpipe.stages.rgbd.intrinsics import intrinsics_from_dict
    parses_or_one_line(intrinsics_from_dict, d, "intr.json")


@SETTINGS
@given(mutated(URDF))
def test_urdf_parses_or_one_line(data):
    from handpipe.stages.urdf_hand import load_urdf_hand
    parses_or_one_line(load_urdf_hand, _write(data, "hand.urdf"), tips={"index": "tip"})


@SETTINGS
@given(mutated(_png()), st.integers(1, 10**9))
def test_png_parses_or_one_line(data, max_pixels):
    from handpipe.stages.rgbd import frames as fr
    d = _write(data, "c.png").parent
    (d / "d.png").write_bytes(_png(4, 3, 16, 0, data=b"".join(b"\x00" + bytes(8) for _ in range(3))))
    parses_or_one_line(fr.read_pair, d / "c.png", d / "d.png", max_pixels=max_pixels)


@SETTINGS
@given(mutated(b"frame,t,color,depth,subject\n0,0.0,color/0.png,depth/0.png,S1\n1,0.1,color/1.png,depth/1.png,S1\n"))
def test_frames_csv_parses_or_one_line(data):
    from handpipe.stages.rgbd import frames as fr
    p = _write(data, "frames.csv")
    parses_or_one_line(fr.read_recording, p.parent)


@SETTINGS
@given(mutated(b"file,subject,session,rate_hz,calibration\nrec.txt,S1,1,100,cal.json\n"))
def test_trials_csv_parses_or_one_line(data):
    from handpipe.stages.glove import annotations as ann
    parses_or_one_line(ann.read_trials_sidecar, _write(data, "trials.csv"))


@SETTINGS
@given(mutated(b"1 10 grasp\n11 20 hold\n"))
def test_interval_annotations_parse_or_one_line(data):
    from handpipe.stages.glove import formats as fmt
    parses_or_one_line(fmt.read_graspdb_annotations, _write(data, "a_annot-.txt"))


@SETTINGS
@given(st.recursive(st.one_of(st.none(), st.booleans(), st.floats(), st.text(max_size=4), st.integers()),
                    lambda c: st.one_of(st.lists(c, max_size=3), st.dictionaries(st.text(max_size=6), c, max_size=3)), max_leaves=8))
def test_mapping_parses_or_one_line(obj):
    from handpipe.stages.glove.layouts import load_layout
    from handpipe.stages.glove.mapping import load_mapping
    base = json.loads((REPO / "schemas" / "gloves" / "mapping_human24_default.json").read_text())
    base["joints"]["index_pip"] = {"terms": {"index_pip": obj}} if not isinstance(obj, dict) else obj
    parses_or_one_line(load_mapping, _write(json.dumps(base).encode(), "m.json"), load_layout("cyberglove22"))


@SETTINGS
@given(mutated(b'{"kind": "glove_calibration", "layout": "cyberglove22", "sensors": {}}'), st.sampled_from([".json", ".txt", ".cal"]))
def test_calibration_parses_or_one_line(data, suffix):
    from handpipe.stages.glove.calibration import load_calibration
    from handpipe.stages.glove.layouts import load_layout
    parses_or_one_line(load_calibration, _write(data, "cal" + suffix), load_layout("cyberglove22"))


# ---------------------------------------------------------------------------------------------- named cases
@pytest.fixture()
def cli_one_line(run_cli):
    """``cli_one_line(*args)``: a CLI run that must fail with exactly one line on stderr; returns the line."""
    return lambda *args: _cli_one_line(run_cli, *args)


def _cli_one_line(run_cli, *args):
    COUNTS["tried"] += 1
    code, out, err = run_cli(*args)
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert code == 1 and len(lines) == 1 and lines[0].startswith("error: "), (code, err)
    assert "Traceback" not in err
    COUNTS["one_line"] += 1
    return lines[0]


def _glove_dir(tmp_path, name="rec"):
    d = tmp_path / name
    d.mkdir()
    src = REPO / "sample_data" / "glove" / "graspdb" / "01_ex01-rad-001-grasp-su01.txt"
    (d / src.name).write_bytes(src.read_bytes())
    return d


def _rgbd_dir(tmp_path, edit=None):
    import shutil
    d = tmp_path / "rgbd" / "su01"
    shutil.copytree(REPO / "sample_data" / "rgbd" / "su01", d)
    if edit:
        edit(d)
    return d


def test_urdf_loop_and_truncation_name_the_joint_or_line(tmp_path, cli_one_line):
    loop = URDF.replace(b'<parent link="palm"/><child link="a"/>', b'<parent link="b"/><child link="a"/>')
    p = tmp_path / "loop.urdf"
    p.write_bytes(loop)
    msg = cli_one_line("hands", "show", str(p))
    assert "loop" in msg and "j1" in msg or "j2" in msg
    p.write_bytes(URDF[:300])
    assert "hands" and ":" in cli_one_line("hands", "show", str(p))
    two = URDF.replace(b"</robot>", b'<joint name="j4" type="revolute"><parent link="palm"/><child link="b"/><axis xyz="1 0 0"/>'
                                    b'<limit lower="0" upper="1"/></joint></robot>')
    p.write_bytes(two)
    assert "j4" in cli_one_line("hands", "show", str(p))


def test_png_declaring_a_huge_image_is_refused_from_the_header(tmp_path, cli_one_line):
    from handpipe.stages.rgbd import png
    huge = _png(4, 3)
    huge = huge[:16] + struct.pack(">II", 30000, 30000) + huge[24:]
    body = huge[12:29]
    huge = huge[:29] + struct.pack(">I", zlib.crc32(body)) + huge[33:]
    with pytest.raises(png.PNGError, match="30000x30000 = 900000000 pixels"):
        png.decode(huge)

    def edit(d):
        for sub in ("color", "depth"):
            f = sorted((d / sub).glob("*.png"))[0]
            b = f.read_bytes()
            b = b[:16] + struct.pack(">II", 20000, 20000) + b[24:]
            f.write_bytes(b[:29] + struct.pack(">I", zlib.crc32(b[12:29])) + b[33:])
    d = _rgbd_dir(tmp_path, edit)
    msg = cli_one_line("ingest", "rgbd", str(d), "--out", str(tmp_path / "ds"), "--jobs", "1", "--max-pixels", "1000000")
    assert "20000x20000" in msg and not (tmp_path / "ds").exists()


def test_bad_idat_crc_is_refused(tmp_path):
    from handpipe.stages.rgbd import png
    b = bytearray(_png())
    i = b.index(b"IDAT") + 4
    b[i + 2] ^= 0xFF   # data changed, CRC kept
    with pytest.raises(png.PNGError, match="CRC mismatch in the 'IDAT'"):
        png.decode(bytes(b))


@pytest.mark.parametrize("args", [["--chunk", "-3"], ["--chunk", "0"], ["--depth-scale", "inf"], ["--depth-scale", "nan"],
                                  ["--jobs", "-2"], ["--max-pixels", "0"], ["--export-cloud", "-1"]])
def test_rgbd_options_are_validated(tmp_path, args, cli_one_line):
    d = _rgbd_dir(tmp_path)
    msg = cli_one_line("ingest", "rgbd", str(d), "--out", str(tmp_path / "ds"), *args)
    assert args[0] in msg and not (tmp_path / "ds").exists()


@pytest.mark.parametrize("args", [["--rate", "inf"], ["--rate", "-1"], ["--rate=nan"], ["--jobs", "-1"], ["--max-bad-fraction", "2"]])
def test_glove_options_are_validated(tmp_path, args, cli_one_line):
    d = _glove_dir(tmp_path)
    msg = cli_one_line("ingest", "glove", str(d), "--out", str(tmp_path / "ds"), *args)
    assert args[0].split("=")[0] in msg and not (tmp_path / "ds").exists()


@pytest.mark.parametrize("row,expect", [("99999999999999999999,0.0", "non-negative integer frame id"),
                                        ("-1,0.0", "non-negative integer"), ("1.5,0.0", "non-negative integer"),
                                        ("0,0.5", "unique frame ids"), ("777,inf", "finite time"), ("777,nan", "finite time")])
def test_frames_csv_ids_and_times(tmp_path, row, expect, cli_one_line):
    def edit(d):
        lines = (d / "frames.csv").read_text().splitlines()
        parts = lines[2].split(",")
        f, t = row.split(",")
        lines[2] = ",".join([f, t] + parts[2:])
        (d / "frames.csv").write_text("\n".join(lines) + "\n")
    d = _rgbd_dir(tmp_path, edit)
    msg = cli_one_line("ingest", "rgbd", str(d), "--out", str(tmp_path / "ds"), "--jobs", "1")
    assert expect in msg and "frames.csv:3" in msg


def test_image_paths_outside_the_recording_are_refused(tmp_path, cli_one_line):
    def edit(d):
        text = (d / "frames.csv").read_text().replace("color/000001.png", "../../../../etc/passwd", 1)
        (d / "frames.csv").write_text(text)
    d = _rgbd_dir(tmp_path, edit)
    msg = cli_one_line("ingest", "rgbd", str(d), "--out", str(tmp_path / "ds"), "--jobs", "1")
    assert "outside" in msg and "--allow-outside-paths" in msg and "root:" not in msg


@pytest.mark.parametrize("intr,expect", [({"fx": True}, "fx"), ({"fx": 1e308}, "focal"), ({"fx": 1e-300}, "focal"),
                                         ({"camera_matrix": {"data": [1, 2, 3]}}, "9 numbers"),
                                         ({"intrinsic_matrix": ["x"] * 9}, "9 numbers"), ({"width": 1.5}, "width")])
def test_implausible_intrinsics(tmp_path, intr, expect, cli_one_line):
    base = {"fx": 525.0, "fy": 525.0, "cx": 160.0, "cy": 120.0}
    if "camera_matrix" in intr or "intrinsic_matrix" in intr:
        base = {}
    p = tmp_path / "intr.json"
    p.write_text(json.dumps({**base, **intr}))
    d = _rgbd_dir(tmp_path)
    msg = cli_one_line("ingest", "rgbd", str(d), "--out", str(tmp_path / "ds"), "--intrinsics", str(p), "--jobs", "1")
    assert expect in msg and str(p) in msg


def test_mapping_coefficient_must_be_a_number(tmp_path, cli_one_line):
    base = json.loads((REPO / "schemas" / "gloves" / "mapping_human24_default.json").read_text())
    j = next(k for k, v in base["joints"].items() if v.get("terms"))
    t = next(iter(base["joints"][j]["terms"]))
    base["joints"][j]["terms"][t] = "x"
    p = tmp_path / "m.json"
    p.write_text(json.dumps(base))
    msg = cli_one_line("ingest", "glove", str(_glove_dir(tmp_path)), "--out", str(tmp_path / "ds"), "--mapping", str(p))
    assert "'x'" in msg and j in msg


def test_mat_of_strings(tmp_path, cli_one_line):
    import scipy.io as sio
    p = tmp_path / "rec" / "s.mat"
    p.parent.mkdir()
    sio.savemat(p, {"glove": np.array(["abc", "def"])})
    msg = cli_one_line("ingest", "glove", str(p), "--out", str(tmp_path / "ds"), "--rate", "100")
    assert str(p) in msg and "numeric" in msg


def test_calibration_path_outside_the_input_is_refused_and_not_quoted(tmp_path, cli_one_line):
    d = _glove_dir(tmp_path)
    secret = tmp_path / "secret.txt"
    secret.write_text("TOPSECRET :x: [red]x[/red]\n")
    (d / "trials.csv").write_text("file,calibration\n01_ex01-rad-001-grasp-su01.txt,../secret.txt\n")
    msg = cli_one_line("ingest", "glove", str(d), "--out", str(tmp_path / "ds"), "--units", "raw")
    assert "outside" in msg and "TOPSECRET" not in msg
    # allowed: the file is read, and its unknown content is still not quoted
    msg = cli_one_line("ingest", "glove", str(d), "--out", str(tmp_path / "ds"), "--units", "raw", "--allow-outside-paths")
    assert "unknown kind" in msg and "TOPSECRET" not in msg


def test_error_text_is_printed_without_markup_or_emoji(tmp_path, cli_one_line):
    d = tmp_path / "a [bold]b[red] :x:"
    d.mkdir()
    (d / "junk.txt").write_text("not a glove file at all\n")
    msg = cli_one_line("ingest", "glove", str(d), "--out", str(tmp_path / "ds"))
    assert "a [bold]b[red] :x:" in msg and "❌" not in msg


def test_fingertips_missing_a_coordinate_and_numeric_ids(tmp_path):
    from handpipe.stages.retarget_table import check_fingertips
    df = pd.DataFrame({"subject": ["S1"], "session": [1], "sample": [0], **{f"{f}_tip_{a}": [0.01] for f in ("thumb", "index")
                                                                           for a in "xyz"}})
    import pyarrow as pa

    COUNTS["tried"] += 1
    with pytest.raises(HandpipeError, match="thumb_tip_z missing"):
        check_fingertips(pa.Table.from_pandas(df.drop(columns=["thumb_tip_z"])), "tips.csv")
    COUNTS["one_line"] += 1
    t, fingers = check_fingertips(pa.Table.from_pandas(df), "tips.csv")
    assert t.column("session").to_pylist() == ["1"] and fingers == ["thumb", "index"]   # string ids before any IK
    df["session"] = [2.0]
    assert check_fingertips(pa.Table.from_pandas(df), "tips.csv")[0].column("session").to_pylist() == ["2"]


def test_fingerprint_does_not_depend_on_how_paths_are_typed(tmp_path, monkeypatch, run_cli):
    d = _glove_dir(tmp_path)
    monkeypatch.chdir(tmp_path)
    assert run_cli("-q", "ingest", "glove", "rec", "--out", "ds")[0] == 0
    code, out, err = run_cli("ingest", "glove", str(d.resolve()), "--out", str((tmp_path / "ds").resolve()))
    assert code == 0 and "skipped" in err


def test_zz_report_counts(capsys):
    with capsys.disabled():
        print(f"\nhostile input: {COUNTS['tried']} bad inputs tried / {COUNTS['one_line']} parsed or one-line errors")
