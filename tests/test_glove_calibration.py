"""Glove layouts, calibrations (gain/offset, point maps, matrices) and the sensor->human24 mapping."""
from __future__ import annotations

import json
import re

import numpy as np
import pytest

from handpipe.pipeline.errors import InputError
from handpipe.schemas import HUMAN24_JOINTS, SchemaError, resource_dir
from handpipe.stages.glove.calibration import GainOffsetCalibration, MatrixCalibration, PointMapCalibration, load_calibration
from handpipe.stages.glove.layouts import load_layout
from handpipe.stages.glove.mapping import load_mapping

L22 = load_layout("cyberglove22")
L18 = load_layout("cyberglove18")


def test_layouts_are_data():
    assert L22.n_sensors == 22 and L18.n_sensors == 18
    assert [i + 1 for i, a in enumerate(L18.active) if not a] == [7, 8, 11, 15, 19]
    assert [i + 1 for i, a in enumerate(L22.active) if not a] == [8]
    assert L22.resolve("G_IndexPIJ") == "index_pipj" and L22.resolve("I-PIPJ") == "index_pipj"
    assert L22.resolve("nope") is None


def test_bad_layout_file_names_field(tmp_path):
    d = json.loads((resource_dir("gloves") / "cyberglove22.json").read_text())
    d["slots"] = d["slots"][:20]
    p = tmp_path / "l.json"
    p.write_text(json.dumps(d))
    with pytest.raises(SchemaError, match="'slots'.*23.*20"):
        load_layout(p)


def test_gain_offset_roundtrip_and_save(tmp_path):
    rng = np.random.default_rng(0)
    cal = GainOffsetCalibration(L22.sensors, rng.uniform(0.005, 0.02, 22), rng.uniform(60, 160, 22))
    raw = rng.integers(1, 255, (100, 22)).astype(np.uint8)
    ang = cal.apply(raw)
    np.testing.assert_allclose(ang, cal.gain * (raw - cal.offset))
    np.testing.assert_allclose(cal.invert(ang), raw, atol=1e-9)
    p = tmp_path / "c.json"
    cal.save(p)
    back = load_calibration(p, L22)
    np.testing.assert_allclose(back.apply(raw), ang)
    # an 18-sensor glove uses the subset of a 22-sensor calibration
    sub = load_calibration(p, L18)
    np.testing.assert_allclose(sub.apply(raw[:, L18_IN_22]), ang[:, L18_IN_22])


L18_IN_22 = [L22.sensors.index(s) for s in L18.sensors]


def test_point_map_lut_invert_and_extrapolation(tmp_path):
    rng = np.random.default_rng(1)
    pts = [np.column_stack([np.sort(rng.uniform(0.1, 0.9, 3)), np.sort(rng.uniform(-40, 90, 3))]) for _ in range(22)]
    pts[3] = pts[3][:, ::-1] * [1, 1]  # a decreasing map (raw sorted, angle falling)
    pts[3] = np.column_stack([np.sort(pts[3][:, 0]), np.sort(pts[3][:, 1])[::-1]])
    cal = PointMapCalibration(L22.sensors, pts, "deg", 254.0)
    raw = rng.integers(1, 255, (500, 22)).astype(np.uint8)
    np.testing.assert_allclose(cal.apply(raw), cal.apply(raw.astype(float)), atol=1e-12)  # LUT == float path
    # through the points exactly (in rad), extrapolated linearly outside
    x = np.array([[p[1, 0] * 254 for p in pts]])
    np.testing.assert_allclose(np.degrees(cal.apply(x))[0], [p[1, 1] for p in pts], atol=1e-9)
    ang = cal.apply(raw.astype(float))
    np.testing.assert_allclose(cal.invert(ang), raw, atol=1e-9)
    p = tmp_path / "pm.json"
    cal.save(p)
    np.testing.assert_allclose(load_calibration(p, L22).apply(raw), cal.apply(raw))


def test_matrix_calibration_and_graspit_file(tmp_path):
    rng = np.random.default_rng(2)
    m = np.eye(22) * 0.01 + rng.normal(scale=1e-4, size=(22, 22))
    b = rng.normal(size=22)
    cal = MatrixCalibration(L22.sensors, m, b)
    raw = rng.integers(1, 255, (50, 22)).astype(float)
    np.testing.assert_allclose(cal.apply(raw), raw @ m.T + b)
    np.testing.assert_allclose(cal.invert(cal.apply(raw)), raw, atol=1e-6)
    p = tmp_path / "m.json"
    cal.save(p)
    np.testing.assert_allclose(load_calibration(p, L22).apply(raw), cal.apply(raw))
    # GraspIt! calibration_*.txt: "n_dof n_sensors", n_dof rows of slopes, then intercepts (24 CyberGlove channels)
    g = rng.normal(size=(20, 24))
    gi = rng.normal(size=20)
    txt = "20 24\n" + "\n".join(" ".join(f"{v:f}" for v in r) for r in g) + "\n" + " ".join(f"{v:f}" for v in gi) + "\n"
    q = tmp_path / "calibration_1.txt"
    q.write_text(txt)
    gc = load_calibration(q, L22)
    assert gc.matrix.shape == (20, 22) and gc.outputs[0] == "dof_1"
    slots = np.zeros((1, 24))
    slots[0, L22.active_slots] = raw[0]
    np.testing.assert_allclose(gc.apply(raw[:1])[0], np.round(g, 6) @ slots[0] + np.round(gi, 6), atol=1e-9)


def test_calibration_errors_name_file_and_line(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text('{"cyberglove_calibration": [\n["G_ThumbRotate", [[0.1, -60.0], [0.4, 60.0]]],\n["G_Bogus", [[0.1, 0], [0.2, 1]]],\n]}\n')
    with pytest.raises(InputError, match=r"c.yaml:3: expected a sensor name .* found unknown sensor 'G_Bogus'"):
        load_calibration(p, L22)
    p.write_text('{"cyberglove_calibration": [\n["G_ThumbRotate", [[0.1, -60.0], [0.4, 60.0]]],\n]}\n')
    with pytest.raises(InputError, match="no entry for thumb_mcpj"):
        load_calibration(p, L22)


def test_shadow_calibrations_load(shared_data):
    d = shared_data / "shadow-cyberglove-config"
    for name in ("right_cyberglove.yaml", "cyberglove.cal"):
        cal = load_calibration(d / name, L22)
        assert isinstance(cal, PointMapCalibration) and cal.sensors == L22.sensors
        # the calibration points map exactly onto their angles
        for j, p in enumerate(cal.points):
            x = np.zeros((1, 22))
            x[0, j] = p[0, 0] * 254
            assert np.degrees(cal.apply(x)[0, j]) == pytest.approx(p[0, 1], abs=1e-9)
    cal = load_calibration(d / "cyberglove.cal", L22)
    i = L22.sensors.index("thumb_abduction")
    # <Joint name="G_ThumbAb">: raw 0.350393712521 -> 50 deg, 0.791338562965 -> 0 deg (a decreasing map)
    x = np.full((1, 22), 128.0)
    x[0, i] = 0.791338562965 * 254
    assert np.degrees(cal.apply(x)[0, i]) == pytest.approx(0.0, abs=1e-6)
    # machine-written Shadow raw values are k/254 (why raw_scale = 254)
    allpts = np.concatenate([p[:, 0] for p in cal.points]) * 254
    assert np.mean(np.abs(allpts - np.round(allpts)) < 1e-5) > 0.9


def test_mapping_default_22_and_18():
    m22 = load_mapping("default", L22)
    m18 = load_mapping("default", L18)
    assert m22.outputs[:24] == HUMAN24_JOINTS and m22.outputs[24:] == ("wrist_fe", "wrist_aa")
    assert m22.estimated == ("index_cmc", "middle_cmc")
    assert set(m18.estimated) == {"index_cmc", "middle_cmc", "index_dip", "middle_dip", "ring_dip", "little_dip"}
    rng = np.random.default_rng(3)
    s = rng.normal(size=(20, 22))
    j = m22.apply(s)
    col = {n: i for i, n in enumerate(m22.outputs)}
    sc = {n: i for i, n in enumerate(L22.sensors)}
    np.testing.assert_allclose(j[:, col["index_mcp_aa"]], s[:, sc["middle_index_abduction"]])
    np.testing.assert_allclose(j[:, col["middle_mcp_aa"]], 0)
    np.testing.assert_allclose(j[:, col["little_mcp_aa"]], -(s[:, sc["ring_middle_abduction"]] + s[:, sc["pinkie_ring_abduction"]]))
    np.testing.assert_allclose(j[:, col["ring_cmc"]] + j[:, col["little_cmc"]], s[:, sc["palm_arch"]])
    np.testing.assert_allclose(m22.to_sensors(j), s, atol=1e-12)
    s18 = rng.normal(size=(20, 18))
    j18 = m18.apply(s18)
    np.testing.assert_allclose(j18[:, col["ring_dip"]], 2 / 3 * j18[:, col["ring_pip"]])
    np.testing.assert_allclose(m18.to_sensors(j18), s18, atol=1e-12)


def test_mapping_file_errors(tmp_path):
    d = json.loads((resource_dir("gloves") / "mapping_human24_default.json").read_text())
    del d["joints"]["index_dip"]["estimate"]
    p = tmp_path / "m.json"
    p.write_text(json.dumps(d))
    load_mapping(p, L22)  # fine with DIP sensors
    with pytest.raises(InputError, match="index_dip.*does not measure"):
        load_mapping(p, L18)
    d["joints"]["thumb_ip"]["terms"] = {"thumb_bogus": 1.0}
    p.write_text(json.dumps(d))
    with pytest.raises(SchemaError, match="thumb_bogus"):
        load_mapping(p, L22)


def test_mapping_apply_with_columns_equals_selected():
    m = load_mapping("default", L22)
    x = np.random.default_rng(4).normal(size=(3000, 23))
    np.testing.assert_allclose(m.apply(x, columns=L22.active_slots), m.apply(x[:, L22.active_slots]), atol=1e-12)
    x[5, 7] = np.nan   # the unused slot (index abduction) must not leak
    assert np.isfinite(m.apply(x, columns=L22.active_slots)).all()


def test_mapping_apply_same_bits_for_row_and_column_major_inputs():
    """The column-major input (the ingest's sensor table) takes the transposed product, 1,024 frames at a time:
    the same bits as the row-major one, at any length (the two-thread split from 131,072 frames on)."""
    for lay in (L22, load_layout("cyberglove18")):
        m = load_mapping("default", lay)
        rng = np.random.default_rng(5)
        for n in (1, 1023, 1025, 140_000):
            x = rng.normal(size=(n, len(m.inputs)))
            c, f = m.apply(np.ascontiguousarray(x)), m.apply(np.asfortranarray(x))
            assert f.flags.f_contiguous and np.array_equal(c, f), (lay.name, n)
            np.testing.assert_allclose(c, x @ m.matrix.T, atol=1e-12)


def test_a_14_sensor_glove_is_one_data_file(tmp_path, monkeypatch):
    """A new glove needs a layout file and nothing else: the channel count picks it, the ingest uses it."""
    import shutil

    import handpipe.schemas as schemas
    from handpipe.stages.glove import layouts
    from handpipe.stages.glove.formats import RawRecording
    from handpipe.stages.glove.ingest import auto_layout, select_channels

    gloves = tmp_path / "gloves"
    shutil.copytree(resource_dir("gloves"), gloves)
    d = json.loads((gloves / "cyberglove18.json").read_text())
    # a 14-sensor glove: no DIPs, no abductions between the fingers (slots 7, 8, 11, 12, 15, 16, 19, 20, 21 off)
    off = {7, 8, 11, 12, 15, 16, 19, 20, 21}
    d["name"], d["n_sensors"] = "glove14", 14
    del d["detect"]  # default: chosen for its 14 active sensors
    for s in d["slots"]:
        s["active"] = s["slot"] not in off
    assert sum(s["active"] for s in d["slots"]) == 14
    (gloves / "glove14.json").write_text(json.dumps(d))
    real = schemas.resource_dir
    monkeypatch.setattr(schemas, "resource_dir", lambda kind: gloves if kind == "gloves" else real(kind))
    layouts._builtin.cache_clear()
    monkeypatch.setattr(layouts, "BUILTIN_LAYOUTS", layouts.builtin_layouts())
    try:
        assert "glove14" in layouts.BUILTIN_LAYOUTS and layouts.detectable_channel_counts() == [14, 18, 22, 23]
        v = np.random.default_rng(0).normal(size=(30, 14))
        rec = RawRecording("g14.csv", "csv", v, np.arange(2, 32), np.arange(30))
        lay = auto_layout(rec)
        assert lay.name == "glove14" and lay.n_sensors == 14
        np.testing.assert_array_equal(select_channels(rec, lay), v)
        with pytest.raises(InputError, match=r"14, 18, 22 or 23 glove channels"):
            auto_layout(RawRecording("g5.csv", "csv", np.zeros((3, 5)), np.arange(3), np.arange(3)))
    finally:
        layouts._builtin.cache_clear()


def test_calibration_errors_name_the_file_and_the_json_position(tmp_path):
    """A matrix calibration with one input removed said 'matrix calibration: expected a 22 x 21 matrix' without the
    file; a truncated JSON gave the JSON decoder's message without its line and column."""
    cal = MatrixCalibration(L22.sensors, np.eye(22) * 0.01, np.zeros(22))
    p = tmp_path / "cal.json"
    cal.save(p)
    d = json.loads(p.read_text())
    d["inputs"] = d["inputs"][:-1]
    p.write_text(json.dumps(d, indent=1))
    with pytest.raises(InputError, match=rf"^{re.escape(str(p))}: matrix calibration: expected a 22 x 21 matrix"):
        load_calibration(p, L22)
    cal.save(p)
    text = p.read_text()
    p.write_text(text[:text.index('"inputs"') + 5])
    with pytest.raises(InputError, match=rf"^{re.escape(str(p))}:\d+: .*invalid JSON \(Unterminated string .* at line \d+, column \d+\)"):
        load_calibration(p, L22)
