"""Shared fixtures.  Real third-party files live in ../shared/data (not in the repo): tests that
need them use the ``shared_data`` fixture and skip cleanly when it is absent.

Factories are fixtures that return a function (``run_cli``, ``glove_rows``, ``make_glove``,
``write_dataset``): tests take them as arguments rather than importing this module."""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("HANDPIPE_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real third-party data not found at {SHARED_DATA} (set HANDPIPE_SHARED_DATA)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(autouse=True, scope="session")
def _private_model_cache(tmp_path_factory):
    """Compiled URDF hands are cached under $HANDPIPE_CACHE_DIR (``stages/urdf_hand.py``): the tests use a cache
    of their own (shared by the session and the CLI processes it starts), never the user's ~/.cache/handpipe."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HANDPIPE_CACHE_DIR", str(tmp_path_factory.mktemp("handpipe-cache")))
        yield


def _table_of(rel: str) -> list[str]:
    """Catalog tables whose path template matches a dataset-relative path."""
    from handpipe.pipeline import catalog

    out = []
    for name, ref in catalog.TABLES.items():
        pat = re.sub(r"\\\{[^}]*\\\}", "[^/]+", re.escape(ref.path))
        if re.fullmatch(pat, rel):
            out.append(name)
    return out


@pytest.fixture(autouse=True)
def declared_inputs_only(monkeypatch):
    """Every stage reads only the dataset tables its catalog entry declares (inputs, or its own outputs):
    table reads are recorded per CLI call and checked when the command hands its work to the runner."""
    from handpipe.pipeline import catalog, cli, io, runner

    reads: list[Path] = []
    read_table, scan_batches, run_stage, main = io.read_table, io.scan_batches, runner.run_stage, cli.main

    def recording(fn):
        def wrapped(path, *a, **k):
            reads.append(Path(path))
            return fn(path, *a, **k)
        return wrapped

    def checked_run_stage(stage, dataset, *a, **k):
        spec, root = catalog.STAGES[stage], Path(dataset).resolve()
        allowed = set(spec.inputs) | set(spec.outputs)
        for p in reads:
            try:
                rel = p.resolve().relative_to(root).as_posix()
            except ValueError:
                continue  # not in this dataset
            # a table read through its snapshot resolves to .handpipe/objects/<run>/<table path>
            rel = re.sub(r"^\.handpipe/(objects|snapshots)/[^/]+/", "", rel)
            names = _table_of(rel)
            if names and not allowed & set(names):
                pytest.fail(f"stage {stage} read table {names[0]} ({rel}) without declaring it in "
                            f"pipeline/catalog.py STAGES[{stage!r}].inputs", pytrace=False)
        reads.clear()
        return run_stage(stage, dataset, *a, **k)

    def fresh_main(argv=None):
        reads.clear()
        return main(argv)

    monkeypatch.setattr(io, "read_table", recording(read_table))
    monkeypatch.setattr(io, "scan_batches", recording(scan_batches))
    monkeypatch.setattr(runner, "run_stage", checked_run_stage)
    monkeypatch.setattr(cli, "main", fresh_main)
    return reads


def pytest_generate_tests(metafunc):
    # `dex_urdf`: one test per URDF of the real robot-hand collection (none when the data is absent)
    if "dex_urdf" in metafunc.fixturenames:
        d = SHARED_DATA / "dex-urdf"
        urdfs = sorted(d.glob("*/*.urdf")) if d.is_dir() else []
        metafunc.parametrize("dex_urdf", urdfs, ids=[p.name for p in urdfs])


@pytest.fixture(scope="session")
def run_cli():
    """``run_cli(*args) -> (exit code, stdout, stderr)``: the handpipe CLI in-process."""
    return _run_cli


def _run_cli(*args: str) -> tuple[int, str, str]:
    """Run the handpipe CLI in-process; returns (exit code, stdout, stderr)."""
    import contextlib
    import io as _io

    from handpipe.pipeline import cli, ui

    out, err = _io.StringIO(), _io.StringIO()
    old_out, old_err = ui.out.file, ui.console.file
    ui.out.file, ui.console.file = out, err
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = cli.main(list(args))
    finally:
        ui.out.file, ui.console.file = old_out, old_err
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="session")
def toy_urdf():
    """``toy_urdf(path, tip_links=True) -> path``: writes a three-finger URDF hand (thumb, index, middle)."""
    return _toy_urdf


def _toy_urdf(path, tip_links=True):
    """A three-finger URDF hand (thumb, index, middle; two revolute joints each): with a fixed fingertip link beyond
    each distal joint, or (``tip_links=False``) Barrett-style, the distal joint's own link the finger's last link."""
    fingers = {"thumb": (0.03, 0.02, 0.02), "index": (0.01, 0.0, 0.09), "middle": (-0.01, 0.0, 0.09)}
    xml = ['<?xml version="1.0"?>', '<robot name="toy">', '  <link name="palm"/>']
    for f, (x, y, z) in fingers.items():
        xml += [f'  <link name="{f}_prox"/><link name="{f}_dist"/>',
                f'  <joint name="{f}_j1" type="revolute"><parent link="palm"/><child link="{f}_prox"/><origin xyz="{x} {y} {z}"/>'
                '<axis xyz="0 1 0"/><limit lower="0" upper="1.5"/></joint>',
                f'  <joint name="{f}_j2" type="revolute"><parent link="{f}_prox"/><child link="{f}_dist"/><origin xyz="0 0 0.04"/>'
                '<axis xyz="0 1 0"/><limit lower="0" upper="1.5"/></joint>']
        if tip_links:
            xml += [f'  <link name="{f}_tip"/><joint name="{f}_t" type="fixed"><parent link="{f}_dist"/><child link="{f}_tip"/>'
                    '<origin xyz="0 0 0.03"/></joint>']
    path.write_text("\n".join(xml + ["</robot>", ""]))
    return path


# --------------------------------------------------------------------------- glove tables
GLOVE_FAMILIES = ("circular_power", "prismatic_precision", "prismatic_power")


def _glove_rows(q, *, subject="S1", session="1", trial="t1", t=None, rate=60.0, grasp=None, object=None,
                phase=None, wrist=None) -> pd.DataFrame:
    """One trial of a ``glove`` table from its (n, 24) human24 joint angles (rad): the id columns, the
    joints, the wrist ((n, 2), default 0) and ``estimated``; ``t`` defaults to frame / rate."""
    from handpipe.schemas import HUMAN24_JOINTS, WRIST_JOINTS

    q = np.asarray(q, dtype=np.float64)
    n = len(q)
    col = lambda v: list(v) if isinstance(v, (list, tuple, np.ndarray, pd.Series)) else [v] * n  # noqa: E731
    d = {"subject": col(subject), "session": col(session), "trial": col(trial), "frame": np.arange(n),
         "t": np.arange(n) / rate if t is None else np.asarray(t, dtype=np.float64),
         "grasp": col(grasp), "object": col(object), "phase": col(phase)}
    d.update({j: q[:, i] for i, j in enumerate(HUMAN24_JOINTS)})
    w = np.zeros((n, 2)) if wrist is None else np.asarray(wrist, dtype=np.float64)
    d.update({j: w[:, i] for i, j in enumerate(WRIST_JOINTS)})
    d["estimated"] = [""] * n
    return pd.DataFrame(d)


@pytest.fixture(scope="session")
def glove_rows():
    """``glove_rows(q, subject=, trial=, t=/rate=, grasp=, object=, phase=, wrist=)``: one trial of a glove table."""
    return _glove_rows


def _lowrank_glove(n_subjects=4, trials_per_grasp=2, frames=120, seed=0, noise=0.01, rank=4) -> pd.DataFrame:
    """A glove table with known low-rank structure: q = mid + W z + noise, z per grasp (reach → hold), subject offsets."""
    from handpipe.stages.handmodel import load_hand

    rng = np.random.default_rng(seed)
    h = load_hand("human24")
    lo, hi = np.asarray(h.lower, float), np.asarray(h.upper, float)
    mid, span = (lo + hi) / 2, (hi - lo)
    W = rng.normal(size=(24, rank)) * (0.18 * span[:, None])
    g_mean = {g: rng.normal(size=rank) for g in GLOVE_FAMILIES}
    rows = []
    for s in range(n_subjects):
        off = rng.normal(size=24) * 0.02 * span
        for g in GLOVE_FAMILIES:
            for tr in range(trials_per_grasp):
                ramp = np.clip(np.linspace(-0.2, 1.6, frames), 0, 1)[:, None]
                z = ramp * (g_mean[g] + 0.25 * rng.normal(size=rank)) + 0.1 * rng.normal(size=(frames, rank))
                q = mid + off + z @ W.T + noise * rng.normal(size=(frames, 24))
                rows.append(_glove_rows(q, subject=f"S{s + 1:02d}", trial=f"{g}-{tr}", rate=50.0, grasp=g, object="obj",
                                        phase=np.where(np.arange(frames) < frames // 2, "reach", "hold")))
    return pd.concat(rows, ignore_index=True)


@pytest.fixture(scope="session")
def make_glove():
    """``make_glove(n_subjects=4, trials_per_grasp=2, frames=120, seed=0, noise=0.01, rank=4)``: a low-rank glove
    table over the grasps ``make_glove.families``."""
    _lowrank_glove.families = GLOVE_FAMILIES
    return _lowrank_glove


@pytest.fixture(scope="session")
def write_dataset():
    """``write_dataset(tmp_path, df=None)``: a dataset ``tmp_path/ds`` whose glove table is ``df`` (default: make_glove())."""
    def write(tmp_path: Path, df: pd.DataFrame | None = None) -> Path:
        from handpipe.pipeline import io

        ds = tmp_path / "ds"
        io.write_table(ds / "glove", _lowrank_glove() if df is None else df, "glove")
        return ds
    return write
