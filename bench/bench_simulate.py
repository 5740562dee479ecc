"""Benchmark of grasp synthesis and the session simulator (standalone: python bench/bench_simulate.py).

Prints one table: synthesis time per grasp kind, IK residuals, glove-log throughput, RGB-D
rendering rate, a full sample-size session, and the glove truth recovery through
``handpipe ingest glove`` (max error / bound, RMS / predicted RMS, in degrees).
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def _t(fn, n=1):
    t0 = time.perf_counter()
    for _ in range(n):
        out = fn()
    return (time.perf_counter() - t0) / n, out


def _rgbd_accuracy(d: Path, run_cli, io) -> list[tuple[str, str, str]]:
    """ingest rgbd of the simulated frames against their truth (informational: the RGB-D stage owns its targets)."""
    t0 = time.perf_counter()
    code, out, err = run_cli("--quiet", "ingest", "rgbd", str(d / "sim" / "rgbd"), "--out", str(d / "ds"))
    rows = [("ingest rgbd of it", f"{time.perf_counter() - t0:.1f} s", f"exit {code}")]
    if code:
        return rows
    ft = io.read_table(d / "ds" / "fingertips")
    tm = io.read_table(d / "sim" / "truth" / "markers.parquet")
    errs, vis = [], 0
    for f in ("thumb", "index", "middle", "ring", "little"):
        tr = tm[tm.label == f"{f}_tip"][["subject", "frame", "x_hand", "y_hand", "z_hand", "visible"]]
        m = ft.merge(tr, on=["subject", "frame"])
        e = np.linalg.norm(m[[f"{f}_tip_x", f"{f}_tip_y", f"{f}_tip_z"]].to_numpy() - m[["x_hand", "y_hand", "z_hand"]].to_numpy(), axis=1)
        errs.append(e[np.isfinite(e)])
        vis += int((m.visible > 0.5).sum())
    e = np.concatenate(errs) * 1e3
    rows.append(("rgbd fingertips in the hand frame vs truth", f"{np.median(e):.2f} mm", f"median; 95% {np.percentile(e, 95):.2f} mm; "
                 f"{len(e)} found of {len(ft) * 5} ({vis} more than half visible)"))
    a = io.read_table(d / "ds" / "subjects" / "subjects.parquet")
    b = io.read_table(d / "sim" / "truth" / "subjects.parquet")
    m = a.merge(b, on="subject")
    fe = np.concatenate([(m[f"{f}_length_m"] - m[f"{f}_length"]).to_numpy() for f in ("thumb", "index", "middle", "ring", "little")]) * 1e3
    rows.append(("rgbd finger lengths (open-hand frame) vs truth", f"{np.abs(fe).max():.2f} mm", f"max |error|, mean {fe.mean():+.2f} mm"))
    return rows


def main() -> int:
    from functools import partial

    from handpipe.pipeline import io
    from handpipe.pipeline.recordings import RecordingWriter
    from handpipe.stages.simulate import run_simulation as _run

    run_simulation = partial(_run, recording_writer=RecordingWriter)
    from handpipe.stages import grasp_synthesis as gs
    from handpipe.stages import simulate as sim
    from handpipe.stages.glove.layouts import load_layout
    from handpipe.stages.subjects import make_subjects

    rows: list[tuple[str, str, str]] = []
    s = make_subjects(3)[2]
    model = s.model()
    for label, (o, t) in (("power (wrap + thumb IK)", ("cylinder_d40", "hold")),
                          ("circular power", ("sphere_d70", "hold")),
                          ("precision sphere (NR IK)", ("sphere_d55", "handle")),
                          ("prismatic precision (NR IK)", ("cylinder_d40", "handle")),
                          ("pinch (NR IK)", ("pen", "write"))):
        dt, g = _t(lambda o=o, t=t: gs.synthesize_grasp(model, o, t), 3)
        rows.append((f"synthesize {label}", f"{dt * 1e3:.1f} ms", f"IK residual {g.ik_residual * 1e3:.3f} mm"))

    rng = np.random.default_rng(0)
    g = gs.synthesize_grasp(model, "cylinder_d60", "hold")
    layout = load_layout("cyberglove22")
    sm = sim.make_sensor_model(model, layout, rng)
    dt, tr = _t(lambda: sim.simulate_trial(model, s, g, 1000.0, rng), 3)
    rows.append(("trial trajectory (10 s at 1 kHz)", f"{dt * 1e3:.1f} ms", f"{len(tr.t) / dt / 1e6:.2f} M frames/s"))
    dt, _ = _t(lambda: sim.glove_readings(tr, sm, rng), 3)
    rows.append(("glove readings (cross-talk, noise, 8 bit)", f"{dt * 1e3:.1f} ms", f"{len(tr.t) / dt / 1e6:.2f} M frames/s"))

    trials = [sim.simulate_trial(model, s, gs.synthesize_grasp(model, o, t), 40.0, rng, trial=f"t{i}")
              for i, (o, t) in enumerate(sim.DEFAULT_GRASPS[:4])]
    dt, frames = _t(lambda: sim.render_subject_frames(model, s, trials, rng, 320, 240))
    rows.append(("RGB-D frames 320x240 (view search + render + truth)", f"{dt / len(frames) * 1e3:.0f} ms/frame", f"{len(frames)} frames"))
    dt, frames = _t(lambda: sim.render_subject_frames(model, s, trials[:2], rng, 640, 480))
    rows.append(("RGB-D frames 640x480", f"{dt / len(frames) * 1e3:.0f} ms/frame", f"{len(frames)} frames"))

    from conftest import run_cli

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        dt, summary = _t(lambda: run_simulation(d / "sim", n_subjects=5, seed=0, rate=40.0, faults=0.001))  # = sample_data
        size = sum(p.stat().st_size for p in (d / "sim").rglob("*") if p.is_file())
        c = summary["counts"]
        rows.append(("simulate sample session (5 subj x 14 grasps, RGB-D)", f"{dt:.1f} s",
                     f"{c['trials']} trials, {c['glove_frames']} glove frames, {c['rgbd_frames']} RGB-D, {size / 1e6:.1f} MB"))
        t0 = time.perf_counter()
        code, out, err = run_cli("--quiet", "ingest", "glove", str(d / "sim" / "glove"), "--out", str(d / "ds"))
        n_q = len(io.read_table(d / "ds" / "quarantine" / "glove.parquet")) if code == 0 else -1
        rows.append(("ingest glove of it", f"{time.perf_counter() - t0:.1f} s",
                     f"exit {code}; quarantined {n_q} rows, {c['corrupted_glove_rows']} corrupted by the simulator"))
        got = io.read_table(d / "ds" / "glove")
        truth = io.read_table(d / "sim" / "truth" / "joints.parquet")
        m = got.merge(truth, on=["subject", "trial", "frame"], suffixes=("", "_true"))
        ratio, se, pred, worst_deg = 0.0, [], [], 0.0
        for subj, gg in m.groupby("subject"):
            b = summary["recovery"]["subjects"][subj]["bound_rad"]
            r = summary["recovery"]["subjects"][subj]["rms_rad"]
            for j in b:
                e = np.abs(gg[j] - gg[f"{j}_true"]).to_numpy()
                if b[j] > 0:
                    ratio = max(ratio, float(e.max() / b[j]))
                    se.append(e ** 2)
                    pred.append(np.full(len(e), r[j] ** 2))
                worst_deg = max(worst_deg, float(np.rad2deg(e.max())))
        rms = np.rad2deg(np.sqrt(np.concatenate(se).mean()))
        prms = np.rad2deg(np.sqrt(np.concatenate(pred).mean()))
        bmax = max(max(v["bound_rad"].values()) for v in summary["recovery"]["subjects"].values())
        rows.append(("glove truth recovery: max error / bound", f"{ratio:.2f}", f"max {worst_deg:.2f} deg, largest bound {np.rad2deg(bmax):.2f} deg"))
        rows.append(("glove truth recovery: RMS (all measured joints)", f"{rms:.3f} deg", f"predicted {prms:.3f} deg"))
        rows += _rgbd_accuracy(d, run_cli, io)

    w = max(len(r[0]) for r in rows)
    print(f"{'bench_simulate':<{w}}  {'value':>16}  notes")
    for a, b, c in rows:
        print(f"{a:<{w}}  {b:>16}  {c}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
