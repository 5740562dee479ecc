"""``handpipe simulate``: a recording session with known truth — glove logs, RGB-D frames, truth tables.

The simulator itself (layout of the session folder, subjects, glove and camera models) is
``handpipe.stages.simulate.run_simulation``; this command parses the options and prints a summary.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from . import options, ui
from .errors import InputError
from .recordings import RecordingWriter


def simulate_cmd(
    out: Path = typer.Option(..., "--out", help="Folder to write the session into (created; glove/, rgbd/, truth/ inside are replaced)."),
    subjects: int = options.number(5, "--subjects", ge=1, le=10_000, help="Number of subjects: S1–S5 have the hand sizes published by Ficuciello et al., more are random."),
    grasps: str = typer.Option("default", "--grasps", help="'default' (14 grasps spanning the five Cobos families), 'all', or comma-separated object[:task] names."),
    seed: int = options.number(0, "--seed", ge=0, le=2**32 - 1, help="Random seed: the same seed writes identical files."),
    rgbd: bool = typer.Option(True, "--rgbd/--no-rgbd", help="Also render RGB-D frames (open hand + one per grasp)."),
    glove: int = options.number(22, "--glove", ge=1, le=64, help="Glove sensor count: any shipped glove layout's (22; 18 without DIP sensors; a layout file in schemas/gloves/ adds one)."),
    rate: float = options.number(50.0, "--rate", gt=0, le=1e6, help="Glove sampling rate, Hz."),
    image_size: str = typer.Option("320x240", "--image-size", help="RGB-D image size WIDTHxHEIGHT, pixels (≤ 640x480; fx = fy = 525·width/640 px)."),
    jobs: int = options.number(0, "--jobs", ge=0, le=4096, help="Worker processes (one subject each); 0: one per CPU. The files do not depend on it."),
    faults: float = options.number(0.0, "--faults", ge=0, le=1, help="Fraction of glove rows corrupted like real links do (truncated/garbled text lines, "
                                 "dropped bytes/bad terminators in serial records); truth/joints.parquet 'fault' names them."),
    camera_rate: Optional[float] = options.number(None, "--camera-rate", gt=0, le=1e4, help="Synchronised session: per subject one continuous raw glove stream "
                                                "and an RGB-D video of the same motion at this frame rate (Hz), each on its own clock "
                                                "(truth/sync.parquet). Default: one RGB-D frame per grasp."),
    clock_offset: float = options.number(0.0, "--clock-offset", ge=-86400, le=86400, help="With --camera-rate: the glove clock's reading at camera time 0, seconds."),
    clock_drift: float = options.number(0.0, "--clock-drift", ge=-1e5, le=1e5, help="With --camera-rate: glove clock rate minus camera clock rate, ppm "
                                      "(t_glove = offset + (1 + drift·1e-6)·t_camera)."),
    calibration_protocol: Optional[str] = typer.Option(None, "--calibration-protocol", help="With --camera-rate: record a glove "
                                                       "calibration protocol after the open hand: 'default' (isolated=1,explore=60, "
                                                       "about 3 min) or isolated=N,explore=M (N rounds of each finger flexed on "
                                                       "its own, thumb oppositions, spreads; M postures of free exploration)."),
    keypoints: bool = typer.Option(False, "--keypoints", help="Also write keypoints/suNN.csv: the true hand's 21 3D keypoints at "
                                   "every glove frame (camera frame, m, with --keypoint-noise-mm noise), as a hand tracker would."),
    keypoint_noise_mm: float = options.number(2.0, "--keypoint-noise-mm", ge=0, le=1000, help="Gaussian noise of the --keypoints coordinates, mm (s.d.)."),
    glove_miscalibration: Optional[str] = typer.Option(None, "--glove-miscalibration", help="Record the glove through a wrong per-subject "
                                                       "calibration, e.g. gain=0.1,offset_deg=5: each sensor's gain within ±10 %, offset within "
                                                       "±5° (seeded; truth/glove_calibration.parquet undoes it)."),
) -> None:
    """Simulate a recording session with known truth: CyberGlove logs (GraspDB14 text and raw serial captures with
    calibrations), Kinect-like RGB-D frames with markers, and ground-truth tables (joint angles in rad, positions in m)."""
    import os

    from handpipe.stages.simulate import run_simulation

    from . import snapshot
    if (out / snapshot.META).is_dir():
        # simulate writes raw recordings (what `ingest` reads), never into a dataset's managed tables
        raise InputError(f"--out {out}: expected a folder for the simulated raw recordings, found a handpipe dataset "
                         f"({out / snapshot.META}); choose another folder (simulate writes the raw files that `handpipe ingest` "
                         "reads)")
    with ui.progress("simulating subjects", total=subjects) as bar:
        s = run_simulation(out, subjects, grasps, seed, rgbd, glove, rate, image_size, jobs or os.cpu_count() or 1, faults,
                           progress=bar.advance, camera_rate=camera_rate, clock_offset=clock_offset, clock_drift=clock_drift,
                           miscalibration=glove_miscalibration, calibration_protocol=calibration_protocol, keypoints=keypoint_noise_mm / 1000.0 if keypoints else None,
                           recording_writer=RecordingWriter)
    c = s["counts"]
    size = sum(p.stat().st_size for p in Path(out).rglob("*") if p.is_file())
    ui.out.print(f"{out}: {c['subjects']} subjects, {c['trials']} trials ({c['glove_frames']} glove frames), "
                 f"{c['rgbd_frames']} RGB-D frames, {size / 1e6:.1f} MB", soft_wrap=True)
