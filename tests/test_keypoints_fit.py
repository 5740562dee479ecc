"""handpipe fit hand-model: FK keypoints of the sample glove data + 2 mm noise → the joint angles back."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from handpipe.pipeline import io
from handpipe.schemas import FINGERS, HUMAN24_JOINTS, load_table_schema
from handpipe.stages.handmodel import load_hand
from handpipe.stages.keypoints.synth import keypoints_from_joints

TRUTH = Path(__file__).resolve().parents[1] / "sample_data" / "truth"


def _sample(subjects=("S1", "S2"), trials=1):
    J = pd.read_parquet(TRUTH / "joints.parquet")
    S = pd.read_parquet(TRUTH / "subjects.parquet")
    J = J[J["subject"].isin(subjects)]
    keep = J.groupby("subject")["trial"].unique().map(lambda t: list(t[:trials])).sum()
    J = J[J["trial"].isin(keep)].reset_index(drop=True)
    h = load_hand("human24")
    models = {s: h.scaled({f: float(S.loc[S["subject"] == s, f"{f}_length"].iloc[0]) for f in FINGERS}) for s in subjects}
    return J, models


@pytest.fixture(scope="module")
def fitted(run_cli, tmp_path_factory):
    """S1 right-handed, S2 left-handed (mirrored), one trial each, 2 mm noise, seed 0, through the CLI."""
    d = tmp_path_factory.mktemp("kpfit")
    J, models = _sample()
    kp = keypoints_from_joints(J, models, 0.002, np.random.default_rng(0), left_subjects=["S2"])
    kp.to_csv(d / "kp.csv", index=False)
    code, out, err = run_cli("ingest", "keypoints", str(d / "kp.csv"), "--out", str(d / "ds"))
    assert code == 0, err
    code, out, err = run_cli("fit", "hand-model", "--in", str(d / "ds"))
    assert code == 0, err
    hm = io.read_table(d / "ds" / "hand_model")
    return J, models, hm, d / "ds", out


@pytest.mark.slow
def test_fit_recovers_the_joint_angles(fitted):
    J, models, hm, ds, out = fitted
    m = hm.merge(J, on=["subject", "session", "trial", "frame"], suffixes=("", "_true"))
    assert len(m) == len(J) == len(hm)
    err = np.rad2deg(m[list(HUMAN24_JOINTS)].to_numpy() - m[[f"{j}_true" for j in HUMAN24_JOINTS]].to_numpy())
    rms = float(np.sqrt(np.mean(err ** 2)))
    assert rms < 3.0, rms  # the target (measured: 2.40 deg)
    for s in ("S1", "S2"):  # the mirrored left hand as well as the right
        e = err[(m["subject"] == s).to_numpy()]
        assert np.sqrt(np.mean(e ** 2)) < 3.0
    tip = m[[f"{f}_tip_err_m" for f in FINGERS]].to_numpy()
    assert np.median(tip) < 2.5e-3  # fingertip residual of the fit (measured 0.7 mm)
    assert "fingertip residual median" in out


def test_joint_table_is_glove_compatible(run_cli, fitted):
    J, models, hm, ds, out = fitted
    glove = load_table_schema("glove")
    for c in glove.columns:
        assert c.name in hm.columns
        assert load_table_schema("hand_model").column(c.name).unit == c.unit
    assert set(hm["source"]) == {"keypoints"}
    assert hm["residual_m"].notna().all() and (hm["iterations"] > 0).all()
    lo, hi = load_hand("human24").lower, load_hand("human24").upper
    q = hm[list(HUMAN24_JOINTS)].to_numpy()
    assert (q >= lo - 1e-9).all() and (q <= hi + 1e-9).all()  # limits kept
    # synergies and simplified hand models run on it as on a glove table
    code, out, err = run_cli("fit", "synergies", "--in", str(ds), "--table", "hand_model")
    assert code == 0, err
    w = io.read_table(ds / "synergies" / "hand_model" / "synergies.parquet")
    assert len(w)
    code, out, err = run_cli("fit", "shm", "--in", str(ds), "--table", "hand_model")
    assert code == 0, err


def test_fit_needs_the_keypoints_table(run_cli, tmp_path):
    code, out, err = run_cli("fit", "hand-model", "--in", str(tmp_path))
    assert code == 1 and "ingest keypoints" in err


def test_report_shows_the_keypoint_skeleton(run_cli, fitted):
    """The Rerun recording has the keypoint skeleton with one posture per keypoints row."""
    from rerun.chunk import RrdReader

    J, models, hm, ds, out = fitted
    code, out, err = run_cli("report", "--in", str(ds))
    assert code == 0, err
    frames = {}
    for ch in RrdReader(ds / "report" / "handpipe.rrd").store().stream():
        rb = ch.to_record_batch()
        if not ch.is_static and "frame" in rb.schema.names:
            frames.setdefault(ch.entity_path, []).append(rb.column("frame").to_numpy())
    n = len(io.read_table(ds / "keypoints"))
    for f in FINGERS:
        assert len(np.concatenate(frames[f"/world/hand/keypoints/{f}"])) == n
