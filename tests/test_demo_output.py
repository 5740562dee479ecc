"""What `make demo` wrote, read back: the .rrd with the reader of the installed (locked) rerun-sdk.

`.ci/run` runs `make demo` before `make test`, as the README's two commands do; there the recording must
exist. Elsewhere the test skips when the demo has not been run.
"""
from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "demo"
RRD = DEMO / "report" / "handpipe.rrd"


@pytest.fixture(scope="module")
def rrd() -> Path:
    if not RRD.is_file():
        if os.environ.get("CI"):
            pytest.fail(f"{RRD} is missing: CI runs `make demo` before `make test`")
        pytest.skip("run `make demo` first")
    return RRD


def test_demo_recording_is_read_by_the_installed_rerun(rrd):
    import rerun as rr
    from rerun.chunk import RrdReader

    # the file header carries the writer's SDK version: it must be the locked one the viewer is paired with
    head = rrd.read_bytes()[:8]
    assert head[:4] == b"RRF2"
    assert tuple(head[4:7]) == tuple(int(x) for x in rr.__version__.split(".")[:3])

    reader = RrdReader(rrd)
    [rec] = reader.recordings()
    assert rec.application_id == "handpipe" and len(reader.blueprints()) == 1
    frames: dict[str, list[np.ndarray]] = defaultdict(list)
    for ch in reader.store().stream():
        rb = ch.to_record_batch()
        if not ch.is_static and "frame" in rb.schema.names and "Clear:is_recursive" not in rb.schema.names:
            frames[ch.entity_path].append(rb.column("frame").to_numpy())
    glove = pd.read_parquet(DEMO / "glove", columns=["frame"])
    for finger in ("thumb", "index", "middle", "ring", "little"):
        # every glove row is a point of its finger's angle plot and a posture of the FK skeleton
        assert len(np.concatenate(frames[f"/plots/glove/{finger}"])) == len(glove)
        assert len(np.unique(np.concatenate(frames[f"/world/hand/human/{finger}"]))) == len(glove)
    # the RGB-D camera and the retargeted robot are in the same recording
    assert "/world/camera/image/rgb" in frames and "/world/hand/measured/fingertips" in frames
    assert "/world/hand/robot/dexmart/thumb" in frames
