"""The RGB-D renderer (analytic depths of each primitive, z-buffer, noise model) and the recording layout round trip."""
from __future__ import annotations

import json

import numpy as np
import pytest

from handpipe.pipeline.errors import InputError
from handpipe.pipeline.recordings import RecordingWriter
from handpipe.stages.rgbd import frames as fr
from handpipe.stages.rgbd.intrinsics import Intrinsics
from handpipe.stages.rgbd.render import Box, Camera, Capsule, Cylinder, Ellipsoid, KinectNoise, Sphere, color_noise, kinect_noise, look_at, render

CAM = Camera(525.0, 525.0, 319.5, 239.5, 640, 480)


def test_sphere_depth_and_silhouette_match_the_analytic_values():
    c, r = np.array([0.02, -0.01, 0.5]), 0.03
    out = render([Sphere(c, r, (200, 30, 30))], CAM)
    u, v = CAM.fx * c[0] / c[2] + CAM.cx, CAM.fy * c[1] / c[2] + CAM.cy
    # the nearest point of the sphere along the ray through its centre's pixel
    iu, iv = int(round(u)), int(round(v))
    d = np.array([(iu - CAM.cx) / CAM.fx, (iv - CAM.cy) / CAM.fy, 1.0])
    d /= np.linalg.norm(d)
    b = d @ c
    t = b - np.sqrt(b * b - (c @ c - r * r))
    assert out.depth[iv, iu] == pytest.approx(t * d[2], abs=1e-6)
    area = (out.index == 0).sum()
    # projected disc radius of a sphere: f·r / sqrt(z² − r²) (near the axis)
    expect = np.pi * (CAM.fx * r / np.sqrt(c @ c - r * r)) ** 2
    assert area == pytest.approx(expect, rel=0.03)
    assert tuple(out.color[iv, iu]) == (200, 30, 30)  # head-on: full brightness
    assert out.depth[0, 0] == 0 and out.index[0, 0] == -1


@pytest.mark.parametrize("prim, z_front", [
    (Box((0, 0, 0.6), (0.05, 0.04, 0.02), (90, 90, 90)), 0.58),
    (Capsule((-0.05, 0, 0.6), (0.05, 0, 0.6), 0.02, (90, 90, 90)), 0.58),
    (Cylinder((0, 0, 0.62), (0, 0, 0.58), 0.03, (90, 90, 90)), 0.58),  # axis along the view: flat cap in front
    (Ellipsoid((0, 0, 0.6), (0.05, 0.03, 0.02), (90, 90, 90)), 0.58),
])
def test_each_primitive_front_surface(prim, z_front):
    out = render([prim], CAM)
    assert out.depth[240, 320] == pytest.approx(z_front, abs=2e-4)
    assert out.index[240, 320] == 0


def test_rotated_box_and_capsule_ends():
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])  # box long axis turned to image y
    out = render([Box((0, 0, 0.6), (0.05, 0.01, 0.01), (90, 90, 90), R)], CAM)
    cols = np.flatnonzero(out.index[240] == 0)
    rows = np.flatnonzero(out.index[:, 320] == 0)
    assert len(rows) > 3 * len(cols)
    out = render([Capsule((-0.05, 0, 0.6), (0.05, 0, 0.6), 0.01, (90, 90, 90))], CAM)
    u_end = CAM.fx * 0.06 / 0.6 + CAM.cx  # cap reaches 6 cm from the centre
    cols = np.flatnonzero(out.index[240] == 0)
    assert cols.max() == pytest.approx(u_end, abs=1.5)


def test_zbuffer_nearest_wins_and_camera_pose():
    scene = [Box((0, 0, 0.8), (0.2, 0.2, 0.01), (50, 50, 50)), Sphere((0, 0, 0.5), 0.02, (0, 200, 0))]
    out = render(scene, CAM)
    assert out.index[240, 320] == 1 and out.index[240, 200] == 0
    # the same scene seen from a camera moved to x = 0.1 and looking at the sphere
    cam = Camera(525.0, 525.0, 319.5, 239.5, 640, 480, pose=look_at((0.1, 0, 0.0), (0, 0, 0.5), up=(0, -1, 0)))
    uv, z = cam.project(np.array([0, 0, 0.5]))
    out2 = render(scene, cam)
    assert out2.index[int(round(uv[1])), int(round(uv[0]))] == 1
    assert uv[0] == pytest.approx(319.5, abs=1e-6)
    # look_at keeps image up: a point above (world -y with up=(0,-1,0)) projects to smaller v
    uv_up, _ = cam.project(np.array([0, -0.05, 0.5]))
    assert uv_up[1] < uv[1]


def test_kinect_noise_statistics_holes_and_quantisation():
    scene = [Box((0, 0, 0.5), (0.3, 0.3, 0.001), (80, 80, 80)), Sphere((0, 0, 0.45), 0.03, (200, 0, 0))]
    out = render(scene, CAM)
    model = KinectNoise()
    z = kinect_noise(out, np.random.default_rng(0), model)
    flat = (out.index == 0) & (z > 0)
    flat[200:280, 280:360] = False
    err = z[flat] - out.depth[flat]
    sigma = model.sigma_a + model.sigma_b * (0.499 - model.sigma_z0) ** 2
    assert abs(err.mean()) < 2e-4 and err.std() == pytest.approx(np.sqrt(sigma ** 2 + 1e-6 / 12), rel=0.1)
    assert np.allclose(z * 1000, np.round(z * 1000), atol=1e-3)  # quantised to the depth scale (1 mm)
    # holes concentrate on the sphere's silhouette (a 5 cm depth jump)
    edge = np.zeros_like(flat)
    sph = out.index == 1
    edge[1:-1, 1:-1] = sph[1:-1, 1:-1] & ~(sph[:-2, 1:-1] & sph[2:, 1:-1] & sph[1:-1, :-2] & sph[1:-1, 2:])
    assert (z[edge] == 0).mean() > 0.4 and (z[out.index == 0] == 0).mean() < 0.05
    # sigma grows ~quadratically with distance
    far = render([Box((0, 0, 2.0), (2, 2, 0.001), (80, 80, 80))], CAM)
    zf = kinect_noise(far, np.random.default_rng(1), model)
    ok = zf > 0
    assert (zf[ok] - far.depth[ok]).std() > 3 * err.std()


def test_color_noise_is_seeded():
    img = np.full((10, 10, 3), 100, np.uint8)
    a, b = color_noise(img, np.random.default_rng(3)), color_noise(img, np.random.default_rng(3))
    assert np.array_equal(a, b) and a.std() > 1


def test_layout_writer_reader_roundtrip(tmp_path):
    intr = Intrinsics(525.0, 525.0, 319.5, 239.5, 64, 48)
    rng = np.random.default_rng(0)
    colors, depths = [], []
    with RecordingWriter(tmp_path / "rec", intr, depth_scale=1000) as w:
        for i in range(3):
            c = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
            d = rng.uniform(0.4, 0.9, (48, 64)).astype(np.float32)
            d[0, 0] = 0
            w.write(c, d, t=i / 30, subject="S7", trial="t1", grasp="sphere", open_hand=(i == 0))
            colors.append(c)
            depths.append(d)
    recs = fr.discover([tmp_path])
    assert len(recs) == 1 and recs[0].kind == "handpipe"
    rec = recs[0]
    assert rec.intrinsics.fx == 525.0 and rec.intrinsics.depth_scale == 1000.0 and rec.intrinsics.width == 64
    assert list(rec.frames["frame"]) == [0, 1, 2] and rec.frames["t"].iloc[2] == pytest.approx(2 / 30)
    assert list(rec.frames["open_hand"]) == [True, False, False] and rec.frames["subject"].iloc[0] == "S7"
    bgr, raw = fr.read_pair(rec.frames["color"].iloc[1], rec.frames["depth"].iloc[1])
    assert np.array_equal(bgr[:, :, ::-1], colors[1])
    assert np.abs(raw / 1000.0 - depths[1]).max() <= 0.0005 + 1e-6 and raw[0, 0] == 0
    meta = json.loads((tmp_path / "rec" / "intrinsics.json").read_text())
    assert meta["format"] == "handpipe-rgbd"


def test_read_pair_errors(tmp_path):
    import cv2
    c = np.zeros((48, 64, 3), np.uint8)
    cv2.imwrite(str(tmp_path / "c.png"), c)
    cv2.imwrite(str(tmp_path / "d8.png"), np.zeros((48, 64), np.uint8))
    cv2.imwrite(str(tmp_path / "d_small.png"), np.zeros((24, 32), np.uint16))
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="16-bit"):
        fr.read_pair(tmp_path / "c.png", tmp_path / "d8.png")
    with pytest.raises(InputError, match="size"):
        fr.read_pair(tmp_path / "c.png", tmp_path / "d_small.png")
    with pytest.raises(InputError, match="unreadable"):
        fr.read_pair(tmp_path / "bad.png", tmp_path / "d8.png")
    with pytest.raises(InputError, match="nothing there"):
        fr.read_pair(tmp_path / "missing.png", tmp_path / "d8.png")
