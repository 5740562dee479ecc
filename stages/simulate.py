"""Recording-session simulator: synthetic trials with known truth, and what a glove would log of them.

Everything here computes arrays and DataFrames; the files (GraspDB14 text,
serial captures, calibrations, RGB-D frames, truth tables) are written by
``pipeline/cmd_simulate.py`` through the glove and RGB-D writers.

Glove sensor model (per subject; the same for both file formats)
----------------------------------------------------------------
True sensor angles ``s`` (rad) are what the 22 bend sensors would read of the
true posture: the least-squares inverse of the default sensor -> human24 map
(exact, because the simulated postures respect its structure: index and
middle CMC rigid, one palm-arch DoF driving ring/little CMC in the ratio
0.4 : 0.6, no middle-finger abduction).  An 18-sensor glove reads the same
physical sensors minus the DIP ones.  Each sensor i then gives the raw count

    raw_i = round(r0_i + ((I + X) s)_i / g_i + n_i),  n_i ~ N(0, σ²),  clipped to 0..255

with X a small cross-talk matrix (abduction sensors bend with the
neighbouring MCP flexions, flexion sensors with their neighbours), gains g
(rad/count) fitted so every in-limit posture stays inside 12..243 counts
(no saturation), offsets r0 varied per subject.  The subject's calibration is
the exact inverse, a full matrix ``s = M·raw + b`` with ``M = (I + X)⁻¹·diag(g)``
(as a GraspIt!-style matrix calibration would be fitted), saved next to the
serial captures; GraspDB14-style text carries ``M·raw + b`` in radians, like
the acquisition software's output.

Recovery bound.  Ingest computes q̂ = A·(M·raw + b) with A the mapping matrix,
so q̂ − q = A·M·e with e_i = round(x_i + n_i) − x_i, |e_i| ≤ 0.5 + |n_i|.  Per
joint j: |q̂_j − q_j| ≤ Σ_i |(A·M)_ji|·(0.5 + 6σ) (``recovery_bound``; a
Gaussian exceeds 6σ with probability 2·10⁻⁹) and the expected RMS error is
sqrt(Σ_i (A·M)_ji²·(1/12 + σ²)) (``recovery_rms``).  Joints the layout does
not measure (estimated by the mapping, e.g. DIP on an 18-sensor glove) are
outside this bound.

Also here: trials (``simulate_trial``: durations ±10 %, subject posture habits,
8–12 Hz tremor, wrist extension during the reach, host timestamp jitter for
text logs), RGB-D shots (``render_subject_frames``: open hand + mid-hold of
every trial, the view a subject presents to the camera, objects placed where
the synthesis put them; rendering and Kinect noise by ``stages/rgbd/render.py``),
recording faults (``fault_frames``, ``corrupt_text_lines``,
``corrupt_serial_records``) and the truth DataFrames.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from handpipe.schemas import HUMAN24_JOINTS, WRIST_JOINTS

from . import grasp_synthesis as gs
from .subjects import Subject

RAW_LO, RAW_HI = 12.0, 243.0  # counts: the working range every in-limit posture is mapped into
NOISE_COUNTS = 0.35           # σ of the electrical noise, raw counts (CyberGlove: about one count peak to peak)
CROSSTALK_ABD = 0.06          # abduction sensor gain on the neighbouring MCP flexions
CROSSTALK_FLEX = 0.02         # flexion sensor gain on the neighbouring finger's same joint
TREMOR_RAD = np.deg2rad(0.25)  # physiological tremor amplitude (8–12 Hz), rad
TIMESTAMP_JITTER = 0.0005     # s: host timestamp jitter of GraspDB14-style text logs (USB/serial latency)

# The default sample session: ≥ 12 grasps spanning the five Cobos families (object, task).
DEFAULT_GRASPS: tuple[tuple[str, str], ...] = (
    ("cylinder_d40", "hold"),          # prismatic power
    ("cylinder_d60", "hold"),          # prismatic power
    ("mug", "move"),                   # prismatic power (side of the mug)
    ("joystick", "push_rear_button"),  # prismatic power (by the side, Peña-Pitarch Fig. 7)
    ("cylinder_d80", "hold"),          # heavy power
    ("box_medium", "hold"),            # prismatic power
    ("joystick", "move_top"),          # circular power (by the top, Fig. 8)
    ("sphere_d70", "hold"),            # circular power
    ("sphere_d55", "handle"),          # circular precision (Peña-Pitarch's 27.5 mm ball)
    ("sphere_d30", "handle"),          # circular precision
    ("hot_mug", "drink"),              # prismatic precision (by the handle, Peña-Pitarch §3.1)
    ("pen", "write"),                  # prismatic precision (pinch)
    ("cylinder_d40", "handle"),        # prismatic precision
    ("box_large", "hold"),             # heavy power (two hands: D > 0.8 HL)
)


# --------------------------------------------------------------------------- postures in glove structure
def anatomical(q: np.ndarray) -> np.ndarray:
    """Project postures (…, 24) onto the structure the glove map assumes (see module docstring)."""
    q = np.array(q, dtype=float, copy=True)
    J = gs.J
    q[..., J["index_cmc"]] = 0.0
    q[..., J["middle_cmc"]] = 0.0
    q[..., J["middle_mcp_aa"]] = 0.0
    # one palm-arch DoF: ring : little CMC = 0.4 : 0.6 (their ranges 10° and 15°)
    arch = (q[..., J["ring_cmc"]] / 0.4 + q[..., J["little_cmc"]] / 0.6) / 2.0
    q[..., J["ring_cmc"]] = 0.4 * arch
    q[..., J["little_cmc"]] = 0.6 * arch
    return q


def _clip(model, q: np.ndarray) -> np.ndarray:
    return anatomical(np.clip(q, model.lower, model.upper))


# --------------------------------------------------------------------------- trials
@dataclass
class Trial:
    subject: str
    session: str
    trial: str
    grasp: gs.Grasp
    t: np.ndarray          # (n,) s from the start of the recording
    q: np.ndarray          # (n, 24) rad, human24 truth
    wrist: np.ndarray      # (n, 2) rad: wrist_fe, wrist_aa
    phase: np.ndarray      # (n,) phase labels
    durations: dict[str, float] = field(default_factory=dict)

    @property
    def joints26(self) -> np.ndarray:
        return np.hstack([self.q, self.wrist])


def _tremor(n: int, rate: float, rng: np.random.Generator, dims: int) -> np.ndarray:
    """Band-limited (8–12 Hz) noise of unit RMS per column, made in the frequency domain (no per-frame loop)."""
    if n < 4:
        return np.zeros((n, dims))
    f = np.fft.rfftfreq(n, 1.0 / rate)
    band = ((f >= 8.0) & (f <= 12.0)).astype(float)
    if not band.any():  # low sample rates: put it just below Nyquist
        band = (f >= 0.6 * f[-1]).astype(float)
    spec = (rng.normal(size=(dims, len(f))) + 1j * rng.normal(size=(dims, len(f)))) * band
    x = np.fft.irfft(spec, n=n, axis=1).T
    return x / (x.std(axis=0, keepdims=True) + 1e-12)


def simulate_trial(model, subject: Subject, grasp: gs.Grasp, rate: float, rng: np.random.Generator,
                   session: str = "1", trial: str = "t01", t0: float = 0.0, jitter: float = 0.0) -> Trial:
    """One reach-to-grasp recording of ``grasp`` by ``subject`` at ``rate`` Hz.

    ``jitter`` (s): s.d. of the sample-time jitter of a host-timestamped log (GraspDB14 text: the PC
    stamps each record as it arrives); times are rounded to the log's 10 µs and the posture is the
    one at the stamped time.  0 for the glove's own regular clock (serial captures)."""
    off = subject.posture_offset
    # trial-to-trial variability: ±10 % phase durations, small posture scatter around the subject's habit
    dur = {p: float(d * np.clip(rng.normal(1.0, 0.1), 0.75, 1.25) / subject.speed) for p, d in gs.DEFAULT_DURATIONS.items()}
    scatter = rng.normal(0.0, np.deg2rad(1.5), len(HUMAN24_JOINTS))
    q_rest = _clip(model, gs.rest_posture() + 0.5 * off + scatter)
    q_open = _clip(model, gs.open_posture() + 0.3 * off + 0.5 * scatter)
    q_grasp = _clip(model, grasp.q + off + scatter)
    t = np.arange(int(round(sum(dur.values()) * rate))) / rate
    if jitter > 0 and len(t) > 1:
        j = np.clip(rng.normal(0.0, jitter, len(t)), -0.3 / rate, 0.3 / rate)  # stays monotone
        j[0] = 0.0
        t = np.round(t + j, 5)
    t, q, phase = gs.reach_to_grasp(q_rest, q_open, q_grasp, rate, dur, t=t)
    q = q + TREMOR_RAD * _tremor(len(t), rate, rng, q.shape[1])
    q = _clip(model, q)
    # wrist: extends ~12° while the hand opens, back to neutral flexion when holding
    ext = np.deg2rad(rng.uniform(8.0, 16.0))
    open_end = dur["rest"] + dur["open"]
    prof = gs.min_jerk(t / open_end) - gs.min_jerk((t - open_end) / dur["close"])
    wrist = np.stack([-ext * prof, np.deg2rad(rng.uniform(-5, 5)) * prof], axis=1)
    wrist += TREMOR_RAD * _tremor(len(t), rate, rng, 2)
    return Trial(subject.id, session, trial, grasp, t + t0, q, wrist, phase, dur)


# --------------------------------------------------------------------------- glove sensor model
@dataclass
class GloveSensorModel:
    """The physical sensors of one subject's glove session and the calibration that inverts them."""

    sensors: tuple[str, ...]   # layout order
    gain: np.ndarray           # (S,) rad per count
    offset: np.ndarray         # (S,) counts (raw at zero sensor angle)
    crosstalk: np.ndarray      # (S, S) X
    noise: float               # σ in counts

    @property
    def matrix(self) -> np.ndarray:
        """M of the calibration s = M·raw + b."""
        return np.linalg.inv(np.eye(len(self.sensors)) + self.crosstalk) @ np.diag(self.gain)

    @property
    def intercept(self) -> np.ndarray:
        return -self.matrix @ self.offset

    def calibration(self):
        from handpipe.stages.glove.calibration import MatrixCalibration

        return MatrixCalibration(tuple(self.sensors), self.matrix, self.intercept, tuple(self.sensors), "rad")

    def raw(self, s: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """True sensor angles (n, S) rad -> 8-bit readings (n, S) uint8 (cross-talk, noise, quantisation)."""
        y = s @ (np.eye(len(self.sensors)) + self.crosstalk).T
        x = self.offset + y / self.gain + rng.normal(0.0, self.noise, y.shape)
        return np.clip(np.rint(x), 0, 255).astype(np.uint8)

    def raw_float(self, s: np.ndarray) -> np.ndarray:
        y = s @ (np.eye(len(self.sensors)) + self.crosstalk).T
        return self.offset + y / self.gain


def _crosstalk(sensors: tuple[str, ...]) -> np.ndarray:
    """Documented cross-talk pattern: abduction sensors see the MCP flexion of the two fingers they sit between."""
    S = len(sensors)
    X = np.zeros((S, S))
    ix = {n: i for i, n in enumerate(sensors)}
    abd = {"middle_index_abduction": ("index_mcpj", "middle_mcpj"), "ring_middle_abduction": ("middle_mcpj", "ring_mcpj"),
           "pinkie_ring_abduction": ("ring_mcpj", "pinkie_mcpj"), "thumb_abduction": ("thumb_rotation", "index_mcpj")}
    for a, (f1, f2) in abd.items():
        if a in ix:
            for f, sign in ((f1, 1.0), (f2, -1.0)):
                if f in ix:
                    X[ix[a], ix[f]] = sign * CROSSTALK_ABD
    order = ("index", "middle", "ring", "pinkie")
    for j in ("mcpj", "pipj", "dipj"):
        for a, b in zip(order[:-1], order[1:]):
            if f"{a}_{j}" in ix and f"{b}_{j}" in ix:
                X[ix[f"{a}_{j}"], ix[f"{b}_{j}"]] = CROSSTALK_FLEX
                X[ix[f"{b}_{j}"], ix[f"{a}_{j}"]] = CROSSTALK_FLEX
    return X


def physical_sensor_angles(joints26: np.ndarray) -> tuple[np.ndarray, tuple[str, ...]]:
    """What each of the 22 bend sensors measures of a posture (n, 26) (exact inverse of the default map)."""
    from handpipe.stages.glove.layouts import load_layout
    from handpipe.stages.glove.mapping import load_mapping

    m22 = load_mapping("default", load_layout("cyberglove22"))
    return m22.to_sensors(joints26), m22.inputs


def sensor_range(model) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """Min/max of each physical sensor angle over in-limit (anatomical) postures and wrist ±70°/±30°."""
    rng = np.random.default_rng(12345)
    n = 4000
    q = _clip(model, model.lower + rng.uniform(size=(n, model.n_joints)) * (model.upper - model.lower))
    # include the corners of every joint range
    corners = np.vstack([_clip(model, np.tile(model.lower, (1, 1))), _clip(model, np.tile(model.upper, (1, 1)))])
    q = np.vstack([q, corners])
    w = rng.uniform(size=(len(q), 2)) * np.deg2rad([140, 60]) - np.deg2rad([70, 30])
    s, names = physical_sensor_angles(np.hstack([q, w]))
    return s.min(axis=0), s.max(axis=0), names


def make_sensor_model(model, layout, rng: np.random.Generator, noise: float = NOISE_COUNTS) -> GloveSensorModel:
    """A subject's glove: gains/offsets chosen so in-limit postures span RAW_LO..RAW_HI, ±8 % per subject."""
    lo, hi, names22 = sensor_range(model)
    sel = [names22.index(s) for s in layout.sensors]
    lo, hi = lo[sel], hi[sel]
    X = _crosstalk(layout.sensors)
    # the raw range must hold y = (I + X) s: bound it by interval arithmetic over the sensor box
    Xp = np.eye(len(sel)) + X
    ylo = np.clip(Xp, 0, None) @ lo + np.clip(Xp, None, 0) @ hi
    yhi = np.clip(Xp, 0, None) @ hi + np.clip(Xp, None, 0) @ lo
    span = (yhi - ylo) * rng.uniform(1.0, 1.08, len(sel))  # this subject's glove is a little looser
    g = span / (RAW_HI - RAW_LO)
    # about a third of CyberGlove channels read backwards (raw falls as the joint flexes)
    sign = np.where(rng.uniform(size=len(sel)) < 0.3, -1.0, 1.0)
    g = g * sign
    mid_raw = 0.5 * (RAW_LO + RAW_HI) + rng.uniform(-3, 3, len(sel))
    off = mid_raw - 0.5 * (ylo + yhi) / g
    return GloveSensorModel(tuple(layout.sensors), g, off, X, noise)


def recovery_matrix(sensor_model: GloveSensorModel, layout) -> tuple[np.ndarray, tuple[str, ...], tuple[str, ...]]:
    """A·M: how raw-count errors reach the mapped joints; plus output names and the estimated joints."""
    from handpipe.stages.glove.mapping import load_mapping

    m = load_mapping("default", layout)
    return m.matrix @ sensor_model.matrix, m.outputs, m.estimated


def recovery_bound(sensor_model: GloveSensorModel, layout) -> dict[str, float]:
    """Worst-case |recovered − true| per mapped joint (rad): Σ|A·M|·(0.5 + 6σ)."""
    AM, outs, est = recovery_matrix(sensor_model, layout)
    b = np.abs(AM).sum(axis=1) * (0.5 + 6.0 * sensor_model.noise)
    return {o: float(v) for o, v in zip(outs, b) if o not in est}


def recovery_rms(sensor_model: GloveSensorModel, layout) -> dict[str, float]:
    """Expected RMS recovery error per mapped joint (rad): sqrt(Σ (A·M)²·(1/12 + σ²))."""
    AM, outs, est = recovery_matrix(sensor_model, layout)
    r = np.sqrt((AM ** 2).sum(axis=1) * (1.0 / 12.0 + sensor_model.noise ** 2))
    return {o: float(v) for o, v in zip(outs, r) if o not in est}


def glove_readings(trial: Trial, sensor_model: GloveSensorModel, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(raw uint8 (n, S), calibrated angles (n, S) rad) of one trial on one glove."""
    s22, names22 = physical_sensor_angles(trial.joints26)
    s = s22[:, [names22.index(n) for n in sensor_model.sensors]]
    raw = sensor_model.raw(s, rng)
    return raw, sensor_model.calibration().apply(raw)


def to_slots(values: np.ndarray, layout) -> np.ndarray:
    """(n, S) values of the layout's active sensors -> (n, 23) CyberGlove slot order (inactive slots 0)."""
    out = np.zeros((values.shape[0], len(layout.slot_names)))
    out[:, layout.active_slots] = values
    return out


# --------------------------------------------------------------------------- truth tables
def truth_joints_frame(trials: list[Trial], fmt: dict[str, str], faults: dict[str, dict[int, str]] | None = None) -> pd.DataFrame:
    """One row per glove frame: ids, t, phase, labels, the 24 joints and the wrist (rad), and the fault
    (if any) the log carries at that frame."""
    parts = []
    faults = faults or {}
    for tr in trials:
        n = len(tr.t)
        fault = np.full(n, None, dtype=object)
        for k, kind in faults.get(tr.trial, {}).items():
            fault[k] = kind
        d = {"subject": [tr.subject] * n, "session": [tr.session] * n, "trial": [tr.trial] * n,
             "frame": np.arange(n, dtype=np.int64), "t": tr.t - tr.t[0], "phase": tr.phase.astype(str),
             "grasp": [tr.grasp.family or tr.grasp.grasp_type] * n, "object": [tr.grasp.object] * n,
             "format": [fmt.get(tr.trial, "")] * n}
        for j, name in enumerate(HUMAN24_JOINTS):
            d[name] = tr.q[:, j]
        for j, name in enumerate(WRIST_JOINTS):
            d[name] = tr.wrist[:, j]
        d["fault"] = fault
        parts.append(pd.DataFrame(d))
    return pd.concat(parts, ignore_index=True)


def truth_grasps_frame(trials: list[Trial], extra: dict[str, dict] | None = None) -> pd.DataFrame:
    """One row per trial: the decision trail (attributes, type, family, hands, fingers), the posture at hold, timing."""
    rows = []
    for tr in trials:
        g = tr.grasp
        row = {"subject": tr.subject, "session": tr.session, "trial": tr.trial, "object": g.object, "task": g.task,
               "site": g.site, "grasp_type": g.grasp_type, "family": g.family, "hands": int(g.hands),
               "fingers": ",".join(g.fingers), "ik_residual": g.ik_residual,
               "object_x": g.object_centre[0], "object_y": g.object_centre[1], "object_z": g.object_centre[2]}
        for a, v in zip(gs.ATTRIBUTES, g.attributes):
            row[f"attr_{a}"] = int(v)
        b = 0.0
        for p in gs.PHASES:
            row[f"{p}_start"] = float(b)
            b += tr.durations[p]
        row["duration"] = float(b)
        row.update((extra or {}).get(tr.trial, {}))
        rows.append(row)
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------- RGB-D scenes
KINECT_QVGA = {"fx": 262.5, "fy": 262.5, "width": 320, "height": 240}  # Kinect v1 at 320 × 240 (525 px at VGA)


def camera_intrinsics(width: int = 320, height: int = 240) -> dict[str, float]:
    """Kinect-class pinhole intrinsics scaled to the image size (fx = fy = 525 px at 640 × 480)."""
    f = 525.0 * width / 640.0
    return {"fx": f, "fy": f, "cx": (width - 1) / 2.0, "cy": (height - 1) / 2.0, "width": int(width), "height": int(height)}


def _frame_from_z_x(z: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    z = z / np.linalg.norm(z)
    x = x_hint - z * (x_hint @ z)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0, 0]) - z * z[0]
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def object_primitives(grasp: gs.Grasp, palm_centre: np.ndarray, T_world_hand: np.ndarray) -> list:
    """Render primitives (world frame) of the grasped object, placed where the synthesis put it."""
    from handpipe.stages.rgbd import render as R

    obj = gs.OBJECTS[grasp.object]
    part = obj.parts[grasp.site]
    # object frame: z along the grasped part's axis; x from the part towards the palm (a mug's
    # handle points at the hand, its body lies beyond)
    Ro = _frame_from_z_x(np.asarray(grasp.object_axis, float), palm_centre - grasp.object_centre)
    origin = grasp.object_centre - Ro @ np.asarray(part.center, float)
    Tw = np.asarray(T_world_hand, float)

    def W(p):
        return Tw[:3, :3] @ p + Tw[:3, 3]

    prims = []
    for p in obj.parts.values():
        c = origin + Ro @ np.asarray(p.center, float)
        if p.shape == "sphere":
            prims.append(R.Sphere(W(c), p.radius, obj.colour))
        elif p.shape == "cylinder":
            a, b = c - Ro[:, 2] * p.length / 2, c + Ro[:, 2] * p.length / 2
            prims.append(R.Cylinder(W(a), W(b), p.radius, obj.colour))
        else:
            prims.append(R.Box(W(c), np.asarray(p.size, float) / 2, obj.colour, Tw[:3, :3] @ Ro))
    return prims


def view_pose(rng: np.random.Generator, target_hand: np.ndarray, T_world_hand: np.ndarray, open_hand: bool,
              elevation: tuple[float, float] | None = None) -> np.ndarray:
    """A camera pose (camera → world) looking at the back of the hand from where a lab camera would be.

    Elevation above the palm plane 10–70° and azimuth ±150° from the finger direction (open-hand
    frames: 70–85° and ±45°, so every fingertip shows), 0.38–0.48 m away.
    """
    from handpipe.stages.rgbd import render as R

    lo, hi = elevation or ((70, 85) if open_hand else (10, 70))
    el = np.deg2rad(rng.uniform(lo, hi))
    az = np.deg2rad(rng.uniform(-45, 45) if open_hand else rng.uniform(-150, 150))
    dist = rng.uniform(0.38, 0.48)
    v = np.array([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])  # hand frame: x across, y fingers, z back
    Tw = np.asarray(T_world_hand, float)
    target = Tw[:3, :3] @ target_hand + Tw[:3, 3]
    eye = target + Tw[:3, :3] @ (dist * v)
    up = Tw[:3, :3] @ np.array([0.0, 1.0, 0.0])  # fingers up in the image
    return R.look_at(eye, target, up)


def presented_view(model, q: np.ndarray, extra: list, T_world_hand: np.ndarray, markers, rng: np.random.Generator,
                   target_hand: np.ndarray, intr: dict, open_hand: bool, candidates: int = 20) -> np.ndarray:
    """The view a subject would present to the camera: of ``candidates`` random views, the one showing the
    panel and the most fingertip marker pixels (scored on a quick 1/4-size render).  Tips hidden behind the
    object or the hand in every candidate stay hidden: those occlusions are real."""
    from handpipe.stages.rgbd import render as R

    lf = {f: v[0] for f, v in model.link_frames(np.asarray(q, float)[None]).items()}
    prims = R.hand_scene(lf, T_world_hand, markers)
    scene = list(prims) + list(extra)
    tip_rgb = {markers.rgb(markers.marker(lab).color) for lab in markers.tip_labels}
    pan_rgb = {markers.rgb(markers.marker(lab).color) for lab in markers.panel_labels}
    tip_ids = [k for k, p in enumerate(prims) if isinstance(p, R.Sphere) and tuple(p.color) in tip_rgb]
    pan_ids = [k for k, p in enumerate(prims) if isinstance(p, R.Cylinder) and tuple(p.color) in pan_rgb]
    w, h = max(16, intr["width"] // 4), max(12, intr["height"] // 4)
    best, best_score = None, -np.inf
    for _ in range(candidates):
        pose = view_pose(rng, target_hand, T_world_hand, open_hand)
        cam = R.Camera(intr["fx"] / 4, intr["fy"] / 4, (w - 1) / 2, (h - 1) / 2, w, h, pose)
        idx = R.render(scene, cam).index
        tips = sum(min(1.0, np.count_nonzero(idx == k) / 2.0) for k in tip_ids)  # ≥ 2 px at 1/4 size ≈ a detectable blob
        panel = sum(min(1.0, np.count_nonzero(idx == k) / 1.0) for k in pan_ids)
        score = tips + 2.0 * panel  # the panel matters most: without it there is no palm pose
        if score > best_score:
            best, best_score = pose, score
    return best


def random_hand_pose(rng: np.random.Generator) -> np.ndarray:
    """Hand frame → world: a small random tilt so no two frames are seen the same way."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(0, np.deg2rad(8), 3)).as_matrix()
    T[:3, 3] = rng.normal(0, 0.01, 3)
    return T


@dataclass
class RGBDFrame:
    subject: str
    kind: str            # "open_hand" | "grasp"
    trial: str | None
    t: float
    q: np.ndarray        # (24,) rad
    frame: object        # stages.rgbd.render.HandFrame
    camera_pose: np.ndarray  # camera → world


def render_subject_frames(model, subject: Subject, trials: list[Trial], rng: np.random.Generator,
                          width: int = 320, height: int = 240, markers=None) -> list[RGBDFrame]:
    """The open-hand calibration frame, then one frame of each trial in mid-hold (object in the hand)."""
    from handpipe.stages.rgbd import render as R
    from handpipe.stages.rgbd.markers import load_markers

    markers = markers or load_markers("default")
    intr = camera_intrinsics(width, height)
    fi = list(model.fingers)
    zero = np.zeros((1, model.n_joints))
    lf0 = model.link_frames(zero)
    bases = np.array([lf0[f][0, 2, :3, 3] for f in fi if f != "thumb"])
    palm_centre = bases.mean(axis=0) * np.array([1.0, 0.6, 1.0])  # between the wrist and the MCP row
    out = []
    shots = [("open_hand", None, 0.0, anatomical(model.zero()))]
    for tr in trials:
        b = tr.durations["rest"] + tr.durations["open"] + tr.durations["close"] + 0.5 * tr.durations["hold"]
        k = int(np.clip(np.searchsorted(tr.t - tr.t[0], b), 0, len(tr.t) - 1))
        shots.append(("grasp", tr, float(tr.t[k]), tr.q[k]))
    for kind, tr, t, q in shots:
        T_wh = random_hand_pose(rng)
        extra = object_primitives(tr.grasp, palm_centre, T_wh) if tr is not None else []
        pose = presented_view(model, q, extra, T_wh, markers, rng, palm_centre + np.array([0, 0.03, 0.0]), intr,
                              kind == "open_hand")
        cam = R.Camera(intr["fx"], intr["fy"], intr["cx"], intr["cy"], width, height, pose)
        fr = R.render_hand_frame(model, q, cam, T_wh, markers, rng, extra=extra)
        out.append(RGBDFrame(subject.id, kind, tr.trial if tr is not None else None, t, np.asarray(q, float), fr, pose))
    return out


# --------------------------------------------------------------------------- recording faults
FAULT_KINDS_TEXT = ("truncated_line", "garbled_value")
FAULT_KINDS_SERIAL = ("dropped_byte", "bad_terminator")


def fault_frames(n: int, rate: float, rng: np.random.Generator) -> np.ndarray:
    """Indices (sorted, never the first or last frame, never two neighbours) of the frames a log corrupts
    at ``rate``.  Neighbours are avoided because two damaged serial records in a row are one run of junk
    whose record count a reader can only guess; isolated glitches have an unambiguous truth."""
    k = int(rng.binomial(max(n - 2, 0), rate)) if rate > 0 and n > 2 else 0
    if not k:
        return np.zeros(0, dtype=np.int64)
    f = np.sort(rng.choice(np.arange(1, n - 1), size=k, replace=False))
    keep = np.concatenate([[True], np.diff(f) > 1])
    return f[keep].astype(np.int64)


def corrupt_text_lines(data: bytes, frames: np.ndarray, rng: np.random.Generator) -> tuple[bytes, list[str]]:
    """Corrupt the given 0-based lines of a fixed-width text log as real serial/USB glitches do:
    a line cut short (the rest lost) or a value whose digits turned into garbage.  Returns the bytes and
    the kind of fault per frame."""
    lines = data.split(b"\n")
    kinds = []
    for f in frames:
        ln = bytearray(lines[f])
        kind = FAULT_KINDS_TEXT[int(rng.integers(len(FAULT_KINDS_TEXT)))]
        if kind == "truncated_line":
            ln = ln[: int(rng.integers(30, max(31, len(ln) - 20)))]
        else:
            pos = 27 + 9 * int(rng.integers(23)) + 4  # first fraction digit of one of the 23 angles
            ln[pos:pos + 3] = b"#?*"
        lines[f] = bytes(ln)
        kinds.append(kind)
    return b"\n".join(lines), kinds


def corrupt_serial_records(data: bytes, n_sensors: int, frames: np.ndarray, rng: np.random.Generator) -> tuple[bytes, list[str]]:
    """Corrupt the given 0-based records of a serial capture: a byte lost in transmission (the record is
    one byte short) or a damaged terminator (NUL became 0xFF)."""
    R = n_sensors + 2
    buf = bytearray(data)
    kinds, drop = [], []
    for f in frames:
        kind = FAULT_KINDS_SERIAL[int(rng.integers(len(FAULT_KINDS_SERIAL)))]
        if kind == "dropped_byte":
            drop.append(f * R + 1 + int(rng.integers(n_sensors)))
        else:
            buf[f * R + R - 1] = 0xFF
        kinds.append(kind)
    for p in sorted(drop, reverse=True):
        del buf[p]
    return bytes(buf), kinds
