"""A small, vectorised RGB-D renderer: ray casting of spheres, ellipsoids, capsules, boxes and cylinders.

Used by the simulator (sample RGB-D frames of whole grasp sessions) and by the
accuracy tests of ``ingest rgbd`` (frames with known truth).  Everything is in
metres; camera axes are OpenCV's (x right, y down, z forward).

API
---
>>> cam = Camera(fx=525, fy=525, cx=319.5, cy=239.5, width=640, height=480,
...              pose=look_at(eye=(0, 0, 0.5), target=(0, 0, 0)))
>>> scene = [Sphere((0, 0, 0), 0.02, (200, 40, 40)), Box((0, 0, -0.05), (0.2, 0.2, 0.01), (90, 90, 90))]
>>> out = render(scene, cam)          # out.color (h, w, 3) uint8 RGB, out.depth (h, w) float32 m (0 = nothing)
>>> depth = kinect_noise(out, np.random.default_rng(0))   # Kinect-like noisy, quantised depth (m)

``camera.pose`` is the camera's pose in the world (camera → world, 4 × 4);
primitives are given in world coordinates.  ``depth`` holds the z coordinate
in the camera frame (what RGB-D cameras store), not the range along the ray.

Each primitive is ray-cast only inside the screen rectangle of its bounding
sphere, so a 30-primitive hand at 0.5 m renders at 640 × 480 in tens of ms.
Shading is a head-light Lambert term (``ambient + (1 - ambient)·|n·v|``): hue
and saturation of a surface do not change with its orientation, only its
brightness, which is what an HSV marker detector needs to be fair.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Sequence, Union

import numpy as np

Color = tuple[int, int, int]
_NEAR = 1e-3  # m: hits closer than this to the camera centre are ignored


# --------------------------------------------------------------------------- camera
@dataclass(frozen=True)
class Camera:
    """Pinhole camera (pixels) with its pose in the world (camera → world, 4 × 4, OpenCV axes)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def world_to_camera(self) -> np.ndarray:
        return np.linalg.inv(np.asarray(self.pose, dtype=float))

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """(…, 3) world points → camera coordinates (m)."""
        T = self.world_to_camera
        p = np.asarray(points_world, dtype=float)
        return p @ T[:3, :3].T + T[:3, 3]

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(…, 3) world points → (…, 2) pixel coordinates (u right, v down) and (…) depth z (m)."""
        pc = self.to_camera(points_world)
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * pc[..., 0] / z + self.cx, self.fy * pc[..., 1] / z + self.cy], axis=-1)
        return uv, z


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, -1.0, 0.0)) -> np.ndarray:
    """Camera → world pose of a camera at ``eye`` looking at ``target`` (OpenCV axes: image up ≈ ``up``)."""
    eye, target, up = (np.asarray(x, dtype=float) for x in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)  # OpenCV: y points down the image, so camera y ≈ -up and x = y × z = z × up
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: 'up' is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


# --------------------------------------------------------------------------- primitives
def _rot(R) -> np.ndarray:
    return np.eye(3) if R is None else np.asarray(R, dtype=float).reshape(3, 3)


@dataclass(frozen=True)
class Sphere:
    center: Sequence[float]
    radius: float
    color: Color


@dataclass(frozen=True)
class Ellipsoid:
    center: Sequence[float]
    radii: Sequence[float]          # semi-axes along the rotation's columns (m)
    color: Color
    rotation: np.ndarray | None = None  # 3 × 3, local → world


@dataclass(frozen=True)
class Capsule:
    a: Sequence[float]              # segment end points (m); the capsule is every point within radius of a–b
    b: Sequence[float]
    radius: float
    color: Color


@dataclass(frozen=True)
class Cylinder:
    a: Sequence[float]              # centres of the two flat caps (m)
    b: Sequence[float]
    radius: float
    color: Color


@dataclass(frozen=True)
class Box:
    center: Sequence[float]
    half_extents: Sequence[float]   # half sizes along the rotation's columns (m)
    color: Color
    rotation: np.ndarray | None = None  # 3 × 3, local → world


Primitive = Union[Sphere, Ellipsoid, Capsule, Cylinder, Box]


def bounding_sphere(p: Primitive) -> tuple[np.ndarray, float]:
    """Centre and radius (world, m) of a sphere containing the primitive."""
    if isinstance(p, Sphere):
        return np.asarray(p.center, float), float(p.radius)
    if isinstance(p, Ellipsoid):
        return np.asarray(p.center, float), float(np.max(p.radii))
    if isinstance(p, (Capsule, Cylinder)):
        a, b = np.asarray(p.a, float), np.asarray(p.b, float)
        return (a + b) / 2, float(np.linalg.norm(b - a) / 2 + p.radius)
    if isinstance(p, Box):
        return np.asarray(p.center, float), float(np.linalg.norm(p.half_extents))
    raise TypeError(f"not a render primitive: {type(p).__name__}")


# --------------------------------------------------------------------------- intersections
# Each takes ray origins ro (3,) and unit directions rd (n, 3) in camera coordinates and
# returns (t (n,), normal (n, 3)); t = inf where the ray misses.  Formulas after
# Inigo Quilez's closed-form ray-primitive intersections.

def _hit_sphere(rd, c, r):
    oc = -c  # ray origin is the camera centre (0, 0, 0)
    b = rd @ oc
    h = b * b - (oc @ oc - r * r)
    ok = h >= 0
    t = np.where(ok, -b - np.sqrt(np.where(ok, h, 0.0)), np.inf)
    t[t < _NEAR] = np.inf
    n = (rd * t[:, None] - c) / r
    return t, n


def _hit_ellipsoid(rd, c, radii, R):
    inv = 1.0 / np.asarray(radii, float)
    ro_l = (R.T @ (-c)) * inv
    rd_l = (rd @ R) * inv
    a = np.einsum("ij,ij->i", rd_l, rd_l)
    b = rd_l @ ro_l
    cc = ro_l @ ro_l - 1.0
    h = b * b - a * cc
    ok = h >= 0
    t = np.where(ok, (-b - np.sqrt(np.where(ok, h, 0.0))) / a, np.inf)
    t[t < _NEAR] = np.inf
    p_l = ro_l + rd_l * np.where(np.isfinite(t), t, 0.0)[:, None]
    n = (p_l * inv) @ R.T
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return t, n


def _hit_capsule(rd, pa, pb, r):
    ba = pb - pa
    oa = -pa
    baba = ba @ ba
    bard = rd @ ba
    baoa = ba @ oa
    rdoa = rd @ oa
    oaoa = oa @ oa
    a = baba - bard * bard
    b = baba * rdoa - baoa * bard
    c = baba * oaoa - baoa * baoa - r * r * baba
    h = b * b - a * c
    t = np.full(rd.shape[0], np.inf)
    ok = (h >= 0) & (a > 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        tb = (-b - np.sqrt(np.where(ok, h, 0.0))) / np.where(ok, a, 1.0)
    y = baoa + tb * bard
    body = ok & (y > 0) & (y < baba)
    t[body] = tb[body]
    # caps: the sphere at the end the body test fell beyond
    rest = ~body
    if np.any(rest):
        yr = np.where(ok, y, 0.0)[rest]
        rdr = rd[rest]
        oc = np.where((yr <= 0)[:, None], oa, -pb)
        bb = np.einsum("ij,ij->i", rdr, oc)
        cc = np.einsum("ij,ij->i", oc, oc) - r * r
        hh = bb * bb - cc
        okc = hh > 0
        tc = np.where(okc, -bb - np.sqrt(np.where(okc, hh, 0.0)), np.inf)
        # a ray may miss the near cap's sphere test but still hit the far one (steep views)
        oc2 = np.where((yr <= 0)[:, None], -pb, oa)
        bb2 = np.einsum("ij,ij->i", rdr, oc2)
        hh2 = bb2 * bb2 - (np.einsum("ij,ij->i", oc2, oc2) - r * r)
        ok2 = hh2 > 0
        tc2 = np.where(ok2, -bb2 - np.sqrt(np.where(ok2, hh2, 0.0)), np.inf)
        t[rest] = np.minimum(tc, tc2)
    t[t < _NEAR] = np.inf
    p = rd * np.where(np.isfinite(t), t, 0.0)[:, None]
    s = np.clip(((p - pa) @ ba) / baba, 0.0, 1.0)
    n = (p - pa - s[:, None] * ba) / r
    return t, n


def _hit_cylinder(rd, pa, pb, r):
    ba = pb - pa
    oc = -pa
    baba = ba @ ba
    bard = rd @ ba
    baoc = ba @ oc
    k2 = baba - bard * bard
    k1 = baba * (rd @ oc) - baoc * bard
    k0 = baba * (oc @ oc) - baoc * baoc - r * r * baba
    h = k1 * k1 - k2 * k0
    ok = h >= 0
    hs = np.sqrt(np.where(ok, h, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        tb = np.where(k2 > 1e-12, (-k1 - hs) / np.where(k2 > 1e-12, k2, 1.0), np.inf)
        y = baoc + tb * bard
        body = ok & (y > 0) & (y < baba) & np.isfinite(tb)
        tcap = (np.where(y < 0, 0.0, baba) - baoc) / np.where(np.abs(bard) > 1e-12, bard, 1e-12)
    cap = ok & ~body & (np.abs(k1 + k2 * tcap) < hs)
    t = np.where(body, tb, np.where(cap, tcap, np.inf))
    t[t < _NEAR] = np.inf
    p = rd * np.where(np.isfinite(t), t, 0.0)[:, None]
    n_body = (p - pa - (((p - pa) @ ba) / baba)[:, None] * ba) / r
    n_cap = np.where((y < 0)[:, None], -ba, ba) / np.sqrt(baba)
    n = np.where(body[:, None], n_body, n_cap)
    return t, n


def _hit_box(rd, c, half, R):
    ro_l = R.T @ (-c)
    rd_l = rd @ R
    with np.errstate(divide="ignore"):
        inv = 1.0 / np.where(np.abs(rd_l) < 1e-12, 1e-12, rd_l)
    t1 = (-half - ro_l) * inv
    t2 = (half - ro_l) * inv
    tmin = np.minimum(t1, t2)
    tN = tmin.max(axis=1)
    tF = np.maximum(t1, t2).min(axis=1)
    hit = (tN < tF) & (tN > _NEAR)
    t = np.where(hit, tN, np.inf)
    axis = tmin.argmax(axis=1)
    n_l = np.zeros_like(rd_l)
    rows = np.arange(rd.shape[0])
    n_l[rows, axis] = -np.sign(rd_l[rows, axis])
    return t, n_l @ R.T


def _intersect(p: Primitive, rd: np.ndarray, T_cw: np.ndarray):
    R, o = T_cw[:3, :3], T_cw[:3, 3]
    if isinstance(p, Sphere):
        return _hit_sphere(rd, R @ np.asarray(p.center, float) + o, float(p.radius))
    if isinstance(p, Ellipsoid):
        return _hit_ellipsoid(rd, R @ np.asarray(p.center, float) + o, p.radii, R @ _rot(p.rotation))
    if isinstance(p, Capsule):
        return _hit_capsule(rd, R @ np.asarray(p.a, float) + o, R @ np.asarray(p.b, float) + o, float(p.radius))
    if isinstance(p, Cylinder):
        return _hit_cylinder(rd, R @ np.asarray(p.a, float) + o, R @ np.asarray(p.b, float) + o, float(p.radius))
    if isinstance(p, Box):
        return _hit_box(rd, R @ np.asarray(p.center, float) + o, np.asarray(p.half_extents, float), R @ _rot(p.rotation))
    raise TypeError(f"not a render primitive: {type(p).__name__}")


# --------------------------------------------------------------------------- render
@dataclass
class RenderResult:
    color: np.ndarray     # (h, w, 3) uint8 RGB
    depth: np.ndarray     # (h, w) float32, z in the camera frame (m); 0 where no surface
    index: np.ndarray     # (h, w) int32, index into the scene of the visible primitive; -1 background
    cos_view: np.ndarray  # (h, w) float32, |cos| of the angle between surface normal and viewing ray


def _screen_rect(cam: Camera, T_cw: np.ndarray, p: Primitive) -> tuple[int, int, int, int] | None:
    c, r = bounding_sphere(p)
    cc = T_cw[:3, :3] @ c + T_cw[:3, 3]
    if cc[2] + r < _NEAR:
        return None
    if cc[2] - r <= _NEAR:  # the sphere reaches the camera plane: whole image
        return 0, cam.width, 0, cam.height
    zs = np.array([cc[2] - r, cc[2] + r])
    us = cam.fx * np.array([cc[0] - r, cc[0] + r])[:, None] / zs[None, :] + cam.cx
    vs = cam.fy * np.array([cc[1] - r, cc[1] + r])[:, None] / zs[None, :] + cam.cy
    u0, u1 = int(np.floor(us.min())), int(np.ceil(us.max())) + 1
    v0, v1 = int(np.floor(vs.min())), int(np.ceil(vs.max())) + 1
    u0, v0 = max(u0, 0), max(v0, 0)
    u1, v1 = min(u1, cam.width), min(v1, cam.height)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, u1, v0, v1


@lru_cache(maxsize=8)
def _rays(fx: float, fy: float, cx: float, cy: float, w: int, h: int) -> np.ndarray:
    """Unit ray directions (h, w, 3) through every pixel centre (cached per camera model)."""
    u = (np.arange(w) - cx) / fx
    v = (np.arange(h) - cy) / fy
    d = np.empty((h, w, 3))
    d[..., 0] = u[None, :]
    d[..., 1] = v[:, None]
    d[..., 2] = 1.0
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    d.flags.writeable = False
    return d


def pixel_count(p: Primitive, camera: Camera) -> int:
    """Pixels the primitive covers when rendered alone (for visibility truth)."""
    T_cw = camera.world_to_camera
    rect = _screen_rect(camera, T_cw, p)
    if rect is None:
        return 0
    u0, u1, v0, v1 = rect
    d = _rays(camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height)
    t, _ = _intersect(p, d[v0:v1, u0:u1].reshape(-1, 3), T_cw)
    return int(np.isfinite(t).sum())


def render(scene: Sequence[Primitive], camera: Camera, *, background: Color = (24, 24, 28),
           ambient: float = 0.35) -> RenderResult:
    """Ray-cast ``scene`` (world coordinates, m) with ``camera``; nearest surface wins per pixel.

    Pixel centres are at integer (u, v), matching the pinhole model used to
    deproject (``x = (u − cx)·z/fx``).
    """
    h, w = camera.height, camera.width
    T_cw = camera.world_to_camera
    zbuf = np.full((h, w), np.inf)
    index = np.full((h, w), -1, dtype=np.int32)
    shade = np.zeros((h, w), dtype=np.float32)
    d = _rays(camera.fx, camera.fy, camera.cx, camera.cy, w, h)
    for k, p in enumerate(scene):
        rect = _screen_rect(camera, T_cw, p)
        if rect is None:
            continue
        u0, u1, v0, v1 = rect
        rd = d[v0:v1, u0:u1].reshape(-1, 3)
        t, n = _intersect(p, rd, T_cw)
        z = t * rd[:, 2]
        zb = zbuf[v0:v1, u0:u1].reshape(-1)
        win = z < zb
        if not np.any(win):
            continue
        zb[win] = z[win]
        zbuf[v0:v1, u0:u1] = zb.reshape(v1 - v0, u1 - u0)
        idx = index[v0:v1, u0:u1].reshape(-1)
        idx[win] = k
        index[v0:v1, u0:u1] = idx.reshape(v1 - v0, u1 - u0)
        cs = shade[v0:v1, u0:u1].reshape(-1)
        nn = n[win]
        cs[win] = np.abs(np.einsum("ij,ij->i", nn, rd[win])) / np.maximum(np.linalg.norm(nn, axis=1), 1e-12)
        shade[v0:v1, u0:u1] = cs.reshape(v1 - v0, u1 - u0)
    palette = np.array([p.color for p in scene] + [background], dtype=np.float32).reshape(-1, 3)
    base = palette[index]  # index -1 picks the background (last row)
    lit = np.where(index[..., None] >= 0, ambient + (1.0 - ambient) * shade[..., None], 1.0)
    color = np.clip(base * lit + 0.5, 0, 255).astype(np.uint8)
    depth = np.where(np.isfinite(zbuf), zbuf, 0.0).astype(np.float32)
    return RenderResult(color, depth, index, shade)


# --------------------------------------------------------------------------- sensor noise
@dataclass(frozen=True)
class KinectNoise:
    """Kinect-like depth noise (defaults: Kinect v1 at 0.5–1 m, Nguyen et al. 2012; Khoshelham & Elberink 2012).

    axial σ(z) = sigma_a + sigma_b·(z − sigma_z0)²  (m; 1.2 mm at 0.5 m, 2.9 mm at 1.5 m ...),
    part of it correlated over ``corr_px``-pixel blocks (the sensor's correlation window);
    holes: pixels within one pixel of a depth discontinuity (> ``edge_jump`` m) are dropped
    with probability ``edge_dropout``, grazing surfaces (|cos| < ``grazing_cos``) always,
    random pixels with probability ``dropout``; out of [z_min, z_max] → 0; finally
    quantisation to ``1/depth_scale`` m (the PNG's unit).
    """

    sigma_a: float = 0.0012
    sigma_b: float = 0.0019
    sigma_z0: float = 0.4
    corr_fraction: float = 0.5
    corr_px: int = 4
    edge_jump: float = 0.01
    edge_dropout: float = 0.7
    grazing_cos: float = 0.12
    dropout: float = 0.002
    z_min: float = 0.3
    z_max: float = 4.5
    depth_scale: float = 1000.0
    color_sigma: float = 2.0  # colour sensor noise (uint8 levels)


def kinect_noise(result: RenderResult | np.ndarray, rng: np.random.Generator, model: KinectNoise = KinectNoise(),
                 cos_view: np.ndarray | None = None) -> np.ndarray:
    """Noisy, holed, quantised depth (float32 m, 0 = no reading) from a clean render (or a clean depth map)."""
    if isinstance(result, RenderResult):
        z, cos_view = result.depth.astype(np.float64), result.cos_view
    else:
        z = np.asarray(result, dtype=np.float64)
    h, w = z.shape
    valid = z > 0
    sigma = model.sigma_a + model.sigma_b * (z - model.sigma_z0) ** 2
    white = rng.standard_normal((h, w))
    if model.corr_fraction > 0 and model.corr_px > 1:
        k = model.corr_px
        blocks = rng.standard_normal((-(-h // k), -(-w // k)))
        corr = np.repeat(np.repeat(blocks, k, axis=0), k, axis=1)[:h, :w]
        noise = np.sqrt(1 - model.corr_fraction) * white + np.sqrt(model.corr_fraction) * corr
    else:
        noise = white
    out = z + sigma * noise
    # discontinuities: a 4-neighbour much nearer/farther, or a reading next to no reading
    zz = np.where(valid, z, np.nan)
    jump = np.zeros((h, w), dtype=bool)
    with np.errstate(invalid="ignore"):
        jv = (np.abs(zz[1:] - zz[:-1]) > model.edge_jump) | (valid[1:] != valid[:-1])
        jh = (np.abs(zz[:, 1:] - zz[:, :-1]) > model.edge_jump) | (valid[:, 1:] != valid[:, :-1])
    jump[1:] |= jv
    jump[:-1] |= jv
    jump[:, 1:] |= jh
    jump[:, :-1] |= jh
    holes = jump & (rng.random((h, w)) < model.edge_dropout)
    if cos_view is not None:
        holes |= valid & (cos_view < model.grazing_cos)
    holes |= rng.random((h, w)) < model.dropout
    out[holes | ~valid | (z < model.z_min) | (z > model.z_max)] = 0.0
    out = np.round(out * model.depth_scale) / model.depth_scale
    out[out < 0] = 0.0
    return out.astype(np.float32)


def color_noise(color: np.ndarray, rng: np.random.Generator, sigma: float = 2.0) -> np.ndarray:
    """Additive Gaussian sensor noise on a uint8 image (also makes PNGs as heavy to decode as real ones)."""
    if sigma <= 0:
        return color
    noisy = color.astype(np.float32) + rng.normal(0.0, sigma, color.shape).astype(np.float32)
    return np.clip(noisy + 0.5, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- hands with markers
def _orthonormal_from_z(z: np.ndarray) -> np.ndarray:
    z = z / np.linalg.norm(z)
    a = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def hand_scene(link_frames: dict[str, np.ndarray], T_world_hand: np.ndarray, markers, *,
               T_hand_panel: np.ndarray | None = None, skin: Color = (205, 160, 135),
               finger_radius: float | dict[str, float] = 0.0085, palm: bool = True,
               show_markers: Sequence[str] | None = None) -> list[Primitive]:
    """Primitives of a hand with the marker set of ``markers`` (a ``MarkerConfig``).

    ``link_frames``: finger → (n_links + 1, 4, 4) transforms in the hand frame for
    ONE frame (``hand.link_frames(q)[f][i]``), base … tip; capsules join
    consecutive origins.  ``T_world_hand``: hand frame → world (4 × 4).
    Fingertip markers are spheres of the config's radius **centred on the
    kinematic fingertip** (the last frame's origin), i.e. a coloured thimble;
    ``ingest rgbd`` reports that centre.  The panel (plate + 5 disc markers) is
    placed by ``T_hand_panel`` (panel frame → hand frame; default: the
    config's nominal mount).  ``show_markers`` limits which markers are drawn
    (None: all) — for occlusion/missing-marker tests.
    """
    Tw = np.asarray(T_world_hand, dtype=float)

    def W(p):
        return Tw[:3, :3] @ np.asarray(p, float) + Tw[:3, 3]

    prims: list[Primitive] = []
    tips = {}
    for f, frames in link_frames.items():
        r = finger_radius[f] if isinstance(finger_radius, dict) else finger_radius
        o = frames[:, :3, 3]
        pts = [o[0]] + [o[i] for i in range(1, len(o)) if np.linalg.norm(o[i] - o[i - 1]) > 1e-6]
        for i in range(len(pts) - 1):
            # fingers taper a little towards the tip
            prims.append(Capsule(W(pts[i]), W(pts[i + 1]), r * (1.0 - 0.06 * i), skin))
        tips[f] = o[-1]
    if palm and link_frames:
        bases = np.array([fr[1, :3, 3] if len(fr) > 1 else fr[0, :3, 3] for f, fr in link_frames.items() if f != "thumb"])
        if len(bases):
            lo, hi = bases.min(axis=0), bases.max(axis=0)
            c = np.array([(lo[0] + hi[0]) / 2, hi[1] / 2 + 0.005, 0.0])
            half = np.array([(hi[0] - lo[0]) / 2 + 0.01, hi[1] / 2 + 0.005, 0.011])
            prims.append(Box(W(c), half, skin, Tw[:3, :3]))
    show = None if show_markers is None else set(show_markers)
    for f, p in tips.items():
        lab = f"{f}_tip"
        if lab in markers.labels and (show is None or lab in show):
            m = markers.marker(lab)
            prims.append(Sphere(W(p), m.radius, markers.rgb(m.color)))
    T_hp = markers.panel_mount if T_hand_panel is None else np.asarray(T_hand_panel, float)
    T_wp = Tw @ T_hp
    prims.extend(panel_primitives(markers, T_wp, show))
    return prims


def panel_primitives(markers, T_world_panel: np.ndarray, show: set[str] | None = None) -> list[Primitive]:
    """The rigid marker panel: a plate and a disc per reference point (the disc's top-face centre).

    A point with z > 0 in the layout stands on a post; each disc's top face
    centre is the reference point, so disc markers measure surface points.
    """
    Rw, tw = T_world_panel[:3, :3], T_world_panel[:3, 3]

    def W(p):
        return Rw @ np.asarray(p, float) + tw

    pl = markers.plate
    # the discs' top faces are the reference points; the plate's top face lies one disc thickness below
    t_disc = max((markers.marker(lab).thickness for lab in markers.panel_layout), default=0.0)
    prims: list[Primitive] = [Box(W([pl["center"][0], pl["center"][1], -t_disc - pl["thickness"] / 2]),
                                  [pl["half_size"][0], pl["half_size"][1], pl["thickness"] / 2],
                                  tuple(pl["rgb"]), Rw)]
    zax = Rw[:, 2]
    for lab, p in markers.panel_layout.items():
        if show is not None and lab not in show:
            continue
        m = markers.marker(lab)
        p = np.asarray(p, float)
        if p[2] > 1e-4:  # a post from the plate up to the raised point's disc
            prims.append(Cylinder(W([p[0], p[1], -t_disc]), W([p[0], p[1], p[2] - m.thickness]),
                                  m.radius * 0.45, tuple(pl["rgb"])))
        top = W(p)
        prims.append(Cylinder(top - zax * m.thickness, top, m.radius, markers.rgb(m.color)))
    return prims


# --------------------------------------------------------------------------- one frame with its truth
@dataclass
class HandFrame:
    """A rendered, noisy RGB-D frame of a marked hand and what it shows (camera frame, m)."""

    color: np.ndarray          # (h, w, 3) uint8 RGB
    depth: np.ndarray          # (h, w) float32 m, noisy and quantised (0 = no reading)
    clean: RenderResult
    tips_cam: np.ndarray       # (n_fingers, 3) kinematic fingertips = tip-marker centres
    tips_hand: np.ndarray      # (n_fingers, 3) the same in the hand frame
    panel_cam: np.ndarray      # (n_panel, 3) panel reference points (disc top-face centres)
    T_cam_hand: np.ndarray     # 4 × 4 hand → camera (its inverse is what ingest estimates)
    visible: dict[str, float]  # marker label → fraction of its projected area that is visible


def render_hand_frame(hand, q: np.ndarray, camera: Camera, T_world_hand: np.ndarray, markers, rng: np.random.Generator,
                      *, extra: Sequence[Primitive] = (), noise: KinectNoise | None = KinectNoise(),
                      T_hand_panel: np.ndarray | None = None, show_markers: Sequence[str] | None = None,
                      **scene_kw) -> HandFrame:
    """Render ``hand`` (a HandModel) at joint angles ``q`` (n_joints,) with its markers, plus ``extra`` primitives.

    ``noise=None`` gives the clean depth (no noise, no quantisation). ``visible`` compares each marker's
    visible pixels with a render of the marker alone, so occlusion truth is exact.
    """
    q = np.asarray(q, float).reshape(1, -1)
    lf = {f: v[0] for f, v in hand.link_frames(q).items()}
    prims = hand_scene(lf, T_world_hand, markers, T_hand_panel=T_hand_panel, show_markers=show_markers, **scene_kw)
    scene = list(prims) + list(extra)
    out = render(scene, camera)
    T_cw = camera.world_to_camera
    T_ch = T_cw @ np.asarray(T_world_hand, float)
    tips_h = hand.fingertips(q)[0]
    tips_c = tips_h @ T_ch[:3, :3].T + T_ch[:3, 3]
    T_hp = markers.panel_mount if T_hand_panel is None else np.asarray(T_hand_panel, float)
    pan_h = markers.panel_points() @ T_hp[:3, :3].T + T_hp[:3, 3]
    pan_c = pan_h @ T_ch[:3, :3].T + T_ch[:3, 3]
    # visibility: the marker's own primitive(s) alone vs in the scene
    visible = {}
    lab_prims: dict[str, list[int]] = {}
    colors = {markers.rgb(markers.marker(lab).color): lab for lab in markers.tip_labels}
    for k, p in enumerate(prims):
        if isinstance(p, Sphere) and tuple(p.color) in colors:
            lab_prims.setdefault(colors[tuple(p.color)], []).append(k)
    pcol = {markers.rgb(markers.marker(lab).color) for lab in markers.panel_labels}
    disc_ids = [k for k, p in enumerate(prims) if isinstance(p, Cylinder) and tuple(p.color) in pcol]
    shown = [lab for lab in markers.panel_labels if show_markers is None or lab in show_markers]
    for lab, k in zip(shown, disc_ids):
        lab_prims[lab] = [k]
    for lab, ks in lab_prims.items():
        n_alone = sum(pixel_count(prims[k], camera) for k in ks)
        n_vis = int(np.isin(out.index, ks).sum())
        visible[lab] = n_vis / n_alone if n_alone else 0.0
    for lab in markers.labels:
        visible.setdefault(lab, 0.0)
    color = color_noise(out.color, rng, noise.color_sigma) if noise is not None else out.color
    depth = kinect_noise(out, rng, noise) if noise is not None else out.depth
    return HandFrame(color, depth, out, tips_c, tips_h, pan_c, T_ch, visible)
