"""Every command of the ``handpipe`` CLI, declared once: where it lives and its one-line help.

``handpipe --help``, ``handpipe fit --help`` and shell completion read this table and import no command
module; running a command (or asking its ``--help``) imports only the module that defines it
(``pipeline/cli.py``; start-up time in ``bench/bench_startup.py``). Adding a command is one row here plus
its function; ``tests/test_cli.py`` fails when a row and its function disagree.

Kinds of rows:
- ``Group(help)``: a group whose children are the rows under it (``ingest``, ``fit``);
- ``Command(module, attr, help)``: ``attr`` is a Typer command function of ``handpipe.pipeline.<module>``;
- ``Command(..., callback=True)``: a group whose callback is the function (runs when no sub-command is
  given: ``report``), children from the rows under it;
- ``Command(..., app=True)``: ``attr`` is a ``typer.Typer`` app with its own sub-commands (``hands``).
"""
from __future__ import annotations

from typing import NamedTuple


class Group(NamedTuple):
    help: str


class Command(NamedTuple):
    module: str
    attr: str
    help: str
    callback: bool = False
    app: bool = False


ROOT_HELP = ("Human grasp datasets: CyberGlove and RGB-D ingest, retargeting onto robot hands, "
             "postural synergies and simplified hand models, as Parquet tables and Rerun recordings.")

# In the order `handpipe --help` lists them.
COMMANDS: dict[tuple[str, ...], Group | Command] = {
    ("ingest",): Group("Turn raw recordings (CyberGlove logs, RGB-D frames, 3D keypoints) into dataset tables."),
    ("ingest", "glove"): Command("cmd_glove", "ingest_glove_cmd",
                                 "CyberGlove logs → calibrated sensor angles (glove_sensors/), 24-DoF joint angles "
                                 "(glove/), rejected rows in quarantine/."),
    ("ingest", "rgbd"): Command("cmd_rgbd", "ingest_rgbd_cmd",
                                "RGB-D frames → fingertip and palm markers, fingertips in the hand frame, subject "
                                "finger lengths."),
    ("ingest", "keypoints"): Command("cmd_keypoints", "ingest_keypoints_cmd",
                                     "3D hand keypoints (trackers, public datasets) → keypoints, palm_pose, "
                                     "fingertips, subjects."),
    ("fit",): Group("Fit models on dataset tables: retargeting, workspace, synergies, simplified hand models, "
                    "clock sync and glove calibration."),
    ("fit", "retarget"): Command("cmd_retarget", "retarget_cmd",
                                 "Human fingertips or keypoints → robot hand joint angles (closed-loop IK; "
                                 "position, vector or DexPilot)."),
    ("fit", "workspace"): Command("cmd_retarget", "workspace_cmd",
                                  "Sample a hand's joint space: fingertip workspace points with manipulability."),
    ("fit", "synergies"): Command("cmd_synergies", "synergies_cmd",
                                  "Postural synergies (PCA) of a joint-angle table: components, weights, ranges, "
                                  "trajectories."),
    ("fit", "shm"): Command("cmd_synergies", "shm_cmd",
                            "Joint ranking and simplified hand models (1..N DoF) with cross-validated errors; "
                            "or --apply one."),
    ("fit", "compare-synergies"): Command("cmd_synergies", "compare_cmd",
                                          "Principal angles between the synergies of two fits over the same joints."),
    ("fit", "hand-model"): Command("cmd_keypoints", "fit_hand_model_cmd",
                                   "Joint angles of the subject-scaled 24-DoF hand model fitted to 3D keypoints "
                                   "(batched IK)."),
    ("fit", "sync"): Command("cmd_calibrate", "fit_sync_cmd",
                             "Align the glove clock with the camera clock per session (offset and drift)."),
    ("fit", "glove-calibration"): Command("cmd_calibrate", "fit_glove_calibration_cmd",
                                          "Per-subject glove gains and offsets fitted from the camera's fingertips."),
    ("report",): Command("cmd_report", "report_cmd",
                         "Rerun recording and static HTML report of a dataset (or a sub-command).", callback=True),
    ("report", "card"): Command("cmd_catalog", "card_cmd",
                                "Dataset card: which tables exist (rows), which are missing, the runs recorded."),
    ("catalog",): Command("cmd_catalog", "catalog_cmd",
                          "List every stage with the tables it reads and writes."),
    ("simulate",): Command("cmd_simulate", "simulate_cmd",
                           "Simulate a recording session with known truth: glove logs, RGB-D frames, truth tables."),
    ("hands",): Command("cmd_hands", "hands_app",
                        "Hand models: list the shipped ones; show one with its model check; add a URDF hand.", app=True),
    ("dataset",): Command("cmd_dataset", "dataset_app",
                          "Inspect and repair datasets: snapshots, leftovers of interrupted runs, the writer lock.",
                          app=True),
}


def children(path: tuple[str, ...]) -> list[str]:
    """Names of the rows directly under ``path``, in table order."""
    n = len(path)
    return [p[-1] for p in COMMANDS if len(p) == n + 1 and p[:n] == path]
