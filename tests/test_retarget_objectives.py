"""Retargeting objectives (position / vector / DexPilot), smoothing, fidelity columns, configs and `hands add`
(fixed seeds; round trips FK → retarget → FK)."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pytest

from handpipe.pipeline import io
from handpipe.pipeline.errors import InputError
from handpipe.stages import ik
from handpipe.stages import retarget as rt
from handpipe.stages import retarget_config as rc
from handpipe.stages.handmodel import load_hand


def _jumps(q):
    return int((np.abs(np.diff(q, axis=0)).max(axis=1) > 0.1).sum())


def _frame(n, trials=1):
    per = n // trials
    return pd.DataFrame({"subject": ["S1"] * n, "sample": np.arange(n), "trial": np.repeat([f"t{i}" for i in range(trials)], per),
                         "frame": np.tile(np.arange(per), trials)})


def _block_tridiagonal(B, n, seed):
    """Random SPD diagonal blocks A (B, n, n), couplings off (B, n), a right-hand side, and the dense matrix."""
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(B, n, n))
    A = M @ np.swapaxes(M, 1, 2) + 3 * np.eye(n)
    off, rhs = rng.random((B, n)), rng.normal(size=(B, n))
    D = np.zeros((B * n, B * n))
    for t in range(B):
        D[t * n:(t + 1) * n, t * n:(t + 1) * n] = A[t]
        if t < B - 1:
            D[t * n + np.arange(n), (t + 1) * n + np.arange(n)] = -off[t]
            D[(t + 1) * n + np.arange(n), t * n + np.arange(n)] = -off[t]
    return A, off, rhs, D


def test_banded_solve_equals_the_dense_block_tridiagonal_solve():
    A, off, rhs, D = _block_tridiagonal(7, 4, 0)
    assert np.allclose(ik._banded_solve(A, off, rhs).ravel(), np.linalg.solve(D, rhs.ravel()), atol=1e-12)


@pytest.mark.parametrize("n", [1, 16])
def test_banded_solve_of_one_and_many_joints_and_a_matrix_that_is_not_positive_definite(n):
    A, off, rhs, D = _block_tridiagonal(9, n, n)
    x = ik._banded_solve(A, off, rhs)
    np.testing.assert_allclose(D @ x.ravel(), rhs.ravel(), atol=1e-10)
    with pytest.raises(np.linalg.LinAlgError):
        ik._banded_solve(A - 100 * np.eye(n), off, rhs)


def test_polish_tips_makes_near_solutions_exact_without_leaving_their_posture():
    # human24 fingers are redundant (four joints, a 3-D tip): from a start near one of the many exact postures the
    # polish must end on the tips and near that start, not on another posture; a finger without a target keeps its joints
    h = load_hand("human24")
    rng = np.random.default_rng(4)
    q = h.random_path(400, 5, 2)
    tips = h.fingertips(q)
    start = np.clip(q + rng.normal(scale=0.01, size=q.shape), h.lower, h.upper)
    tips[::7, 2] = np.nan
    r = ik.polish_tips(h, tips, h.fingers, start)
    ok = np.isfinite(tips).all(axis=2)
    err = np.linalg.norm(h.fingertips(r.q) - tips, axis=2)[ok]
    assert err.max() < 1e-8
    assert np.abs(r.q - start).max() < 0.1 and np.abs(r.q - q).max() < 0.1
    mid = list(h.chain(h.fingers[2]).vars)
    np.testing.assert_array_equal(r.q[::7][:, mid], start[::7][:, mid])
    assert np.isnan(r.finger_err[::7, 2]).all() and r.iterations.max() <= 30


def test_smoothing_removes_jumps_on_a_redundant_hand_and_stays_exact():
    # human24 fingers have four joints for a 3-D fingertip: equivalent postures exist, the per-frame solve
    # switches between them; the coupled solve must not (the smoothness target of the issue, short sequence)
    h = load_hand("human24")
    q = h.random_path(900, 8, 1)
    assert np.abs(np.diff(q, axis=0)).max() < 0.02
    tips = h.fingertips(q)
    df = _frame(900)
    raw = rt.retarget_frame(h, df, list(h.fingers), tips, smooth=False)
    sm = rt.retarget_frame(h, df, list(h.fingers), tips, smooth=True)
    assert _jumps(raw[list(h.joint_names)].to_numpy()) > 0  # the sequence does provoke switches
    assert _jumps(sm[list(h.joint_names)].to_numpy()) == 0
    assert sm["residual_m"].median() < 1e-7 and sm["residual_m"].max() < 1e-4  # position still exact


def test_chunk_boundaries_continue_from_the_previous_solution():
    h = load_hand("human24")
    q = h.random_path(600, 6, 3)
    tips = h.fingertips(q)
    tasks = [ik.VectorTask(ik.Point("palm"), ik.Point("tip", f)) for f in h.fingers]
    start = rt.solve_ik(h, tips, h.fingers).q
    r = ik.solve_tasks(h, tasks, tips, np.ones((600, 5)), start, np.zeros(600), step_weight=0.01, chunk=64)
    steps = np.abs(np.diff(r.q, axis=0)).max(axis=1)
    at = np.arange(64, 600, 64) - 1  # steps into each chunk's first frame
    assert steps[at].max() < 0.05 and _jumps(r.q) == 0


def test_vector_objective_scaled_round_trip():
    # human vectors = robot palm → tip vectors / s: the vector objective with scaling s recovers the robot posture
    h = load_hand("dexmart")
    q = h.random_path(200, 4, 2)
    tips = h.fingertips(q)
    s = 1.7
    pts = {"wrist": np.zeros((200, 3)), **{f"{f}_tip": tips[:, i] / s for i, f in enumerate(h.fingers)}}
    cfg = rc.load_config(h)
    cfg["vector"]["scaling"] = s
    cfg["vector"]["huber_delta"] = 0.02
    ob = rt.build_objective("vector", cfg, h, pts, np.eye(3), tips, list(h.fingers), rt.sequence_positions(np.zeros(200)))
    assert len(ob.tasks) == 5 and ob.notes  # the MCP vectors are left out: fingertips only
    assert np.allclose(ob.targets, tips)
    r = ik.solve_tasks(h, ob.tasks, ob.targets, ob.weights, np.broadcast_to(h.mid(), q.shape), None,
                       huber_delta=ob.huber_delta, max_iter=60)
    assert np.median(r.err) < 1e-6 and np.abs(r.q - q).max() < 1e-3


def test_dexpilot_projects_close_pinches_with_hysteresis():
    d = np.array([[0.06], [0.04], [0.02], [0.04], [0.06], [0.04]])
    pos = np.arange(6)
    assert rt._hysteresis(d, 0.03, 0.05, pos)[:, 0].tolist() == [False, False, True, True, False, False]
    # a human thumb–index pinch closing to 20 mm: the robot (the same hand) closes further than the human
    h = load_hand("human24")
    q = h.random_path(120, 3, 5)
    tips = h.fingertips(q)
    pts = {"wrist": np.zeros((120, 3)), **{f"{f}_tip": tips[:, i] for i, f in enumerate(h.fingers)}}
    dist = np.linalg.norm(tips[:, 1] - tips[:, 0], axis=1)
    cfg = rc.load_config(h)
    cfg["dexpilot"]["scaling"] = 1.0
    cfg["dexpilot"]["project_dist"] = float(np.percentile(dist, 30))
    cfg["dexpilot"]["escape_dist"] = float(np.percentile(dist, 60))
    ob = rt.build_objective("dexpilot", cfg, h, pts, np.eye(3), tips, list(h.fingers), np.arange(120))
    k = [i for i, t in enumerate(ob.tasks) if str(t.origin) == "index_tip" and str(t.task) == "thumb_tip"][0]
    proj = ob.weights[:, k] > 1
    assert proj.any() and (~proj).any()
    assert np.allclose(np.linalg.norm(ob.targets[proj, k], axis=1), cfg["dexpilot"]["eta1"], rtol=1e-3)
    r = ik.solve_tasks(h, ob.tasks, ob.targets, ob.weights, q, np.zeros(120), huber_delta=ob.huber_delta,
                       step_weight=1.0, max_iter=20)
    got = np.linalg.norm(h.fingertips(r.q)[:, 1] - h.fingertips(r.q)[:, 0], axis=1)
    assert np.median(got[proj]) < 0.5 * np.median(dist[proj])


def test_lowpass_filter():
    q = np.r_[np.zeros((5, 2)), np.ones((5, 2))]
    pos = np.r_[np.arange(5), np.arange(5)]  # two trials: the second starts fresh
    assert np.allclose(rt.lowpass(q, pos, 0.5), q)
    pos = np.arange(10)
    y = rt.lowpass(q, pos, 0.5)
    assert np.allclose(y[5:, 0], 1 - 0.5 ** np.arange(1, 6))


def test_config_validation_and_yaml_override(tmp_path):
    h = load_hand("dexmart")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"dexpilot": {"project_dist": -1}}))
    with pytest.raises(InputError, match=r"bad.json: field dexpilot.project_dist: expected a number > 0"):
        rc.load_config(h, bad)
    bad.write_text(json.dumps({"vector": {"vectors": [{"origin": "palm", "task": "pinky_tip", "human": ["wrist", "index_tip"]}]}}))
    with pytest.raises(InputError, match=r"field vector.vectors\[0\].task: expected a finger of dexmart"):
        rc.load_config(h, bad)
    bad.write_text(json.dumps({"tips": {"indx": "link_3.0_tip"}}))   # a misspelt finger would be a finger of no human finger
    with pytest.raises(InputError, match=r"bad.json: field tips.indx: expected a human finger name \(thumb, index, middle, ring, little\)"):
        rc.load_config(h, bad)
    y = tmp_path / "over.yaml"
    y.write_text("smoothing:\n  step_weight: 0.5\ndexpilot:\n  escape_dist: 0.08\n")
    cfg = rc.load_config(h, y)
    assert cfg["smoothing"]["step_weight"] == 0.5 and cfg["dexpilot"]["escape_dist"] == 0.08
    assert cfg["dexpilot"]["project_dist"] == 0.03 and len(cfg["vector"]["vectors"]) == 10  # the rest: shipped
    # every shipped hand model has a shipped, valid config
    from handpipe.stages.handmodel import list_hands

    for name in list_hands():
        assert rc.load_config(load_hand(name))["sources"][-1].endswith(f"{name}.json")


def _tips_csv(path, h, t):
    """A one-trial fingertips CSV of hand ``h``'s fingertips ``t`` (N, F, 3)."""
    n = len(t)
    d = {"subject": ["S1"] * n, "sample": np.arange(n), "trial": ["t1"] * n, "frame": np.arange(n)}
    for i, f in enumerate(h.fingers):
        for k, a in enumerate("xyz"):
            d[f"{f}_tip_{a}"] = t[:, i, k]
    pd.DataFrame(d).to_csv(path, index=False)
    return path


def test_cli_objectives_write_fidelity_columns(run_cli, tmp_path):
    h = load_hand("dexmart")
    q = h.random_path(150, 4, 7)
    t = h.fingertips(q)
    csv = _tips_csv(tmp_path / "tips.csv", h, t)
    for obj in ("position", "vector", "dexpilot"):
        ds = tmp_path / f"ds_{obj}"
        code, out, err = run_cli("fit", "retarget", "--fingertips", str(csv), "--robot", "dexmart", "--out", str(ds),
                                 "--align", "none", "--no-scale", "--objective", obj, "--lowpass", "0.9")
        assert code == 0, err
        assert "fidelity" in out
        df = io.read_table(ds / "retarget" / "dexmart.parquet")
        assert {"objective_err_m", "pinch_index_human_m", "pinch_index_robot_m", "index_cos"} <= set(df.columns)
        hum = np.linalg.norm(t[:, 1] - t[:, 0], axis=1)
        assert np.allclose(df["pinch_index_human_m"], hum)
        if obj == "position":  # same hand, reachable: the robot copies the human
            assert np.abs(df["pinch_index_robot_m"] - hum).max() < 2e-3 and (df["index_cos"] > 0.999).all()
        meta = io.table_metadata(ds / "retarget" / "dexmart.parquet")
        assert meta["extra"]["objective"] == obj
    code, out, err = run_cli("fit", "retarget", "--fingertips", str(csv), "--robot", "dexmart", "--out", str(tmp_path / "x"),
                             "--objective", "nope")
    assert code != 0 and "--objective: expected one of position, vector, dexpilot" in err


def test_hands_add_urdf_writes_config_and_barrett_gets_the_fix(run_cli, tmp_path, shared_data):
    import shutil

    src = shared_data / "dex-urdf" / "allegro_hand" / "allegro_hand_right.urdf"
    urdf = tmp_path / "allegro.urdf"
    shutil.copy(src, urdf)
    code, out, err = run_cli("hands", "add", str(urdf))
    assert code == 0, err
    cfg_path = tmp_path / "allegro.retarget.json"
    cfg = json.loads(cfg_path.read_text())
    assert cfg["tips"]["thumb"] == "link_15.0_tip" and cfg["dexpilot"]["fingers"][0] == "thumb"
    code, out, err = run_cli("hands", "show", str(urdf))
    flat = out.replace("\n", "")
    assert code == 0 and "retargeting config" in flat and "allegro.retarget.json" in flat
    code, out, err = run_cli("hands", "add", str(urdf))
    assert code != 0 and "--force" in err
    b = tmp_path / "bhand.urdf"
    shutil.copy(shared_data / "dex-urdf" / "barrett_hand" / "bhand_model.urdf", b)
    code, out, err = run_cli("hands", "add", str(b))
    assert code != 0 and "no fingertip link beyond it" in err and "fix:" in err
    assert not (tmp_path / "bhand.retarget.json").exists()


def test_a_urdf_without_tip_links_is_refused_by_fit_retarget_as_by_hands_add(run_cli, tmp_path, toy_urdf):
    # `hands add` refused a Barrett-style URDF (its distal joints move no fingertip) with the fix, but
    # `fit retarget --robot` of the same file ran (rc 0, the distal joints left where they start, no warning)
    urdf = toy_urdf(tmp_path / "claw.urdf", tip_links=False)
    h = load_hand(str(urdf))
    t = h.fingertips(h.random_path(40, 2, 3))
    csv = _tips_csv(tmp_path / "tips.csv", h, t)
    msgs = []
    for args in (("hands", "add", str(urdf)),
                 ("fit", "retarget", "--fingertips", str(csv), "--robot", str(urdf), "--out", str(tmp_path / "ds"), "--align", "none")):
        code, out, err = run_cli(*args)
        assert code != 0 and len(err.strip().splitlines()) == 1, (args, err)
        msgs.append(" ".join(err.split()))
    assert msgs[0] == msgs[1], msgs   # one check, one message
    assert "finger thumb: tip link 'thumb_dist' is the link of its last joint 'thumb_j2'" in msgs[1] and "fix:" in msgs[1]
    assert "(and 2 more finger(s) alike)" in msgs[1] and "--tips thumb=thumb_dist_tip" in msgs[1]
    assert not (tmp_path / "ds" / "retarget").exists() and not (tmp_path / "claw.retarget.json").exists()
    # the same hand with fingertip links beyond the distal joints retargets
    good = toy_urdf(tmp_path / "hand.urdf")
    code, out, err = run_cli("fit", "retarget", "--fingertips", str(csv), "--robot", str(good), "--out", str(tmp_path / "ds2"),
                             "--align", "none")
    assert code == 0, err


def test_hands_add_starts_from_the_shipped_config_of_a_well_known_urdf(run_cli, tmp_path, shared_data):
    # the dex-urdf Allegro has a shipped tuned config (schemas/retarget/allegro_hand_right.json, "urdf": true); `hands add`
    # used to write the generic step weights beside it (0.01 / 1.0), which from then on replaced the tuning (0.3 / 0.7)
    import shutil

    urdf = tmp_path / "allegro_hand_right.urdf"
    shutil.copy(shared_data / "dex-urdf" / "allegro_hand" / "allegro_hand_right.urdf", urdf)
    before = rc.load_config(load_hand(str(urdf)))
    assert before["sources"][-1].endswith("schemas/retarget/allegro_hand_right.json")
    code, out, err = run_cli("hands", "add", str(urdf))
    assert code == 0, err
    flat = " ".join(out.split())
    assert flat.startswith("allegro_hand_right: 16 independent joints") and "[bold]" not in out   # plain output
    assert "started from the shipped config schemas/retarget/allegro_hand_right.json for this URDF (smoothing.step_weight 0.3, vector.step_weight 0.7" in flat
    written = json.loads((tmp_path / "allegro_hand_right.retarget.json").read_text())
    assert written["smoothing"]["step_weight"] == 0.3 and written["vector"]["step_weight"] == 0.7 and "urdf" not in written
    assert "from the shipped config schemas/retarget/allegro_hand_right.json" in written["description"]
    after = rc.load_config(load_hand(str(urdf)))
    assert after["sources"][-1] == str(tmp_path / "allegro_hand_right.retarget.json")
    same = lambda c: {k: v for k, v in c.items() if k not in ("sources", "description", "urdf")}  # noqa: E731
    assert same(after) == same(before)   # following the docs changes nothing


def test_hands_add_out_is_checked_and_nothing_is_left_behind(run_cli, tmp_path, toy_urdf):
    # a directory as --out used to fail with "cfg.tmp: Is a directory" and leave cfg.tmp behind (without --force:
    # "a retargeting config exists already"); a missing directory named the internal x.json.tmp
    urdf = toy_urdf(tmp_path / "toy.urdf")
    (tmp_path / "cfg").mkdir()
    for force in ((), ("--force",)):
        code, out, err = run_cli("hands", "add", str(urdf), "--out", str(tmp_path / "cfg"), *force)
        assert code != 0 and f"--out {tmp_path / 'cfg'}: is a directory, expected a file path" in " ".join(err.split()), err
    code, out, err = run_cli("hands", "add", str(urdf), "--out", str(tmp_path / "nodir" / "x.json"))
    msg = " ".join(err.split())
    assert code != 0 and f"--out {tmp_path / 'nodir' / 'x.json'}: directory {tmp_path / 'nodir'} does not exist" in msg, err
    assert ".tmp" not in err and not (tmp_path / "nodir").exists()
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["cfg", "toy.urdf"]
    code, out, err = run_cli("hands", "add", str(urdf), "--out", str(tmp_path / "cfg" / "toy.json"))
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "cfg").iterdir()) == ["toy.json"]   # no temp file beside it
    assert json.loads((tmp_path / "cfg" / "toy.json").read_text())["tips"] == {"thumb": "thumb_tip", "index": "index_tip",
                                                                                 "middle": "middle_tip"}


def test_one_rigid_fit():
    from handpipe.stages import rigid
    from handpipe.stages.rgbd import palm

    assert palm.kabsch is rigid.kabsch and rt.kabsch is rigid.kabsch


def test_a_well_known_urdf_gets_its_shipped_config_unless_one_sits_beside_it(tmp_path, shared_data):
    # the dex-urdf Allegro hand's step weights ship as schemas/retarget/allegro_hand_right.json ("urdf": true);
    # a config beside the URDF (hands add) wins, and a URDF of another name gets the generated defaults
    src = shared_data / "dex-urdf" / "allegro_hand" / "allegro_hand_right.urdf"
    h = load_hand(str(src))
    cfg = rc.load_config(h)
    assert cfg["sources"][-1].endswith("schemas/retarget/allegro_hand_right.json")
    assert cfg["smoothing"]["step_weight"] == 0.3 and cfg["vector"]["step_weight"] == 0.7
    assert cfg["vector"]["huber_delta"] == rc.VECTOR_DEFAULTS["huber_delta"]   # a partial section keeps the defaults
    other = tmp_path / "my_hand.urdf"
    other.write_text(src.read_text())
    assert rc.load_config(load_hand(str(other)))["sources"] == ["(defaults)"]
    mine = tmp_path / "allegro_hand_right.urdf"
    mine.write_text(src.read_text())
    (tmp_path / "allegro_hand_right.retarget.json").write_text(json.dumps({"smoothing": {"step_weight": 0.05}}))
    cfg = rc.load_config(load_hand(str(mine)))
    assert cfg["sources"][-1].endswith("allegro_hand_right.retarget.json") and cfg["smoothing"]["step_weight"] == 0.05
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"urdf": "yes"}))
    with pytest.raises(InputError, match=r"bad.json: field urdf: expected true or false"):
        rc.load_config(h, bad)


def test_the_solve_runs_single_threaded_blas_even_when_scipy_is_first_imported_by_it():
    # threadpoolctl limits only the BLAS libraries loaded when its block starts; scipy.linalg (the banded solve) used to
    # be loaded first by a URDF load (yourdfpy → trimesh → scipy) and is not when the hand comes from the model cache
    # or is a shipped model: its OpenBLAS then ran unlimited threads (100x slower banded solves on a loaded host)
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import sys
        import numpy as np, pandas as pd
        from handpipe.stages import ik, retarget as rt
        from handpipe.stages.handmodel import load_hand
        assert "scipy.linalg" not in sys.modules, "scipy.linalg imported before the solve"
        seen, solve = [], ik._banded_solve
        def recording(*a):
            from threadpoolctl import threadpool_info
            seen.extend((i["internal_api"], i["num_threads"], i["filepath"]) for i in threadpool_info()
                        if i["user_api"] == "blas")
            return solve(*a)
        ik._banded_solve = recording
        h = load_hand("human24")
        q = h.random_path(60, 4, 2)
        df = pd.DataFrame({"subject": "S1", "sample": np.arange(60), "trial": "t1", "frame": np.arange(60)})
        rt.retarget_frame(h, df, list(h.fingers), h.fingertips(q), smooth=True)
        assert seen and any("scipy" in f for _, _, f in seen), seen
        print(sorted({(api, n) for api, n, _ in seen}))
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    threads = {n for _, n in eval(p.stdout.strip().splitlines()[-1])}
    assert threads == {1}, f"expected every BLAS library at 1 thread during the solve, found {p.stdout.strip()}"


def test_the_relative_stopping_rule_ends_coupled_segments_early_at_the_same_fit():
    # with the step term, a segment stops once an accepted step lowers its cost by less than STOP_GAIN of it;
    # stop_gain=0 is the old rule (every segment ran all max_iter iterations); without the step term nothing changes
    h = load_hand("human24")
    q = h.random_path(600, 6, 3)
    tips = h.fingertips(q) * 1.05          # scaled: not reachable exactly, so the cost plateaus instead of reaching 0
    tasks = [ik.VectorTask(ik.Point("palm"), ik.Point("tip", f)) for f in h.fingers]
    start = rt.solve_ik(h, tips, h.fingers, max_iter=15).q
    W = np.ones((600, 5))
    args = (h, tasks, tips, W, start, np.zeros(600))
    new = ik.solve_tasks(*args, step_weight=0.1, chunk=64, max_iter=30)
    old = ik.solve_tasks(*args, step_weight=0.1, chunk=64, max_iter=30, stop_gain=0.0)
    assert new.iterations.mean() < old.iterations.mean()
    e_new, e_old = (np.nanmedian(np.nanmax(r.err, axis=1)) for r in (new, old))
    assert e_new <= e_old + 1e-4                                  # within 0.1 mm of the fully iterated fit
    assert _jumps(new.q) <= _jumps(old.q) + 1
    a = ik.solve_tasks(h, tasks, tips, W, start, None, max_iter=30)
    b = ik.solve_tasks(h, tasks, tips, W, start, None, max_iter=30, stop_gain=0.0)
    np.testing.assert_array_equal(a.q, b.q)                       # per-frame problems: bit for bit the same


def test_task_jacobians_from_the_moving_points_match_finite_differences():
    # the solver builds each task's Jacobian as Σ_p D_kp J_p over the tasks' moving points (task_points): tips and
    # knuckles shared by several tasks, the palm and a finger base fixed (no column of D)
    h = load_hand("human24")
    q = h.random_path(40, 3, 2)
    P = ik.Point
    tasks = [ik.VectorTask(P("tip", "index"), P("tip", "thumb")), ik.VectorTask(P("tip", "middle"), P("tip", "thumb")),
             ik.VectorTask(P("palm"), P("tip", "thumb")), ik.VectorTask(P("joint", "index", 1), P("tip", "index")),
             ik.VectorTask(P("base", "ring"), P("tip", "ring")), ik.VectorTask(P("tip", "ring"), P("palm"))]
    pts, D = ik.task_points(tasks)
    assert [str(p) for p in pts] == ["index_tip", "thumb_tip", "middle_tip", "index_joint1", "ring_tip"]
    assert D[5].tolist() == [0, 0, 0, 0, -1] and D[4].tolist() == [0, 0, 0, 0, 1] and D[0].tolist() == [-1, 1, 0, 0, 0]
    V, JP = ik._points_fk(h, tasks, q)
    assert JP.shape == (40, 5, 3, h.n_joints)
    J = np.einsum("kp,bpin->bkin", D, JP)
    eps = 1e-6
    for j in range(h.n_joints):
        dq = np.zeros(h.n_joints)
        dq[j] = eps
        fd = (ik._points_fk(h, tasks, q + dq)[0] - ik._points_fk(h, tasks, q - dq)[0]) / (2 * eps)
        np.testing.assert_allclose(J[..., j], fd, atol=1e-7)
    # the Gauss–Newton blocks over the points (W = Dᵀ diag(ω) D) equal the sums over the tasks
    rng = np.random.default_rng(4)
    om, r = rng.random((40, len(tasks))), rng.standard_normal((40, len(tasks), 3))
    A_tasks = np.einsum("bk,bkin,bkim->bnm", om, J, J)
    g_tasks = np.einsum("bk,bkin,bki->bn", om, J, r)
    A_pts, g_pts = ik._normal_equations(JP, om, r, D)
    np.testing.assert_allclose(A_pts, A_tasks, atol=1e-12)
    np.testing.assert_allclose(g_pts, g_tasks, atol=1e-12)
    # each task one point from the palm: the plain form, the same sums
    plain = tasks[2:3] + [ik.VectorTask(P("palm"), P("tip", "little"))]
    pts1, D1 = ik.task_points(plain)
    assert np.array_equal(D1, np.eye(2))
    JP1 = ik._points_fk(h, plain, q)[1]
    A1, g1 = ik._normal_equations(JP1, om[:, :2], r[:, :2], D1, plain=True)
    np.testing.assert_allclose(A1, np.einsum("bk,bkin,bkim->bnm", om[:, :2], JP1, JP1), atol=1e-12)
    np.testing.assert_allclose(g1, np.einsum("bk,bkin,bki->bn", om[:, :2], JP1, r[:, :2]), atol=1e-12)


@pytest.mark.parametrize("name", ["dexmart", "human24"])
def test_robot_vectors_are_the_solvers_vectors_without_its_jacobians(name):
    # robot_vectors (the errors of a solve) runs its own FK pass without Jacobians: every point kind must give the
    # solver's vectors bit for bit
    h = load_hand(name)
    q = h.random_path(300, 5, 1)
    P = ik.Point
    tasks = [ik.VectorTask(P("joint", "index", 1), P("tip", "index")), ik.VectorTask(P("base", "middle"), P("joint", "middle", 2)),
             ik.VectorTask(P("palm"), P("joint", "thumb", 0)), ik.VectorTask(P("tip", "thumb"), P("tip", "ring")),
             ik.VectorTask(P("palm"), P("tip", "little"))]
    v = ik.robot_vectors(h, tasks, q)
    np.testing.assert_array_equal(v, ik._points_fk(h, tasks, q)[0])
    assert np.abs(v).max() > 0.01


@pytest.mark.parametrize("name", ["dexmart", "human24"])
def test_stacked_finger_groups_solve_as_each_finger_alone(name):
    # solve_ik stacks the fingers of equal size into one batched solve: each frame's result must be bit for bit the
    # one of solving that finger on its own (cold starts from the seed table, restarts, some targets out of reach)
    h = load_hand(name)
    rng = np.random.default_rng(7)
    q = h.random_path(300, 4, 3)
    tips = h.fingertips(q) + rng.normal(scale=0.004, size=(300, len(h.fingers), 3))
    both = rt.solve_ik(h, tips, h.fingers)
    for i, f in enumerate(h.fingers):
        alone = rt.solve_ik(h, tips[:, [i]], [f])
        v = list(h.chain(f).vars)
        np.testing.assert_array_equal(both.q[:, v], alone.q[:, v])
        np.testing.assert_array_equal(both.finger_err[:, i], alone.finger_err[:, 0])
    assert len({(len(g.vars), len(g.fingers)) for g in ik._groups(h, h.fingers)}) < len(h.fingers)   # some are stacked


@pytest.mark.parametrize("k", [1, 3])
@pytest.mark.parametrize("d", [3, 6])
def test_nearest_seed_samples_by_numpy_equal_the_kd_trees(k, d):
    """Few rows (a warm-started sequence) find their nearest seed samples with a numpy distance block, many with
    pykdtree's KD-tree: the same samples, nearest first, the same distances, and the same as scipy's cKDTree (which
    the solver used before: its import cost 0.15-0.35 s of a command)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(4)
    P = rng.normal(size=(3000, d)) * 0.05
    X = np.vstack([rng.normal(size=(700, d)) * 0.05, P[:5] + 1e-9, rng.normal(size=(20, d))])   # next to a sample, far
    seeds = ik._Seeds(np.zeros((3000, 4)), P)
    seeds.BRUTE_MAX = 1 << 40
    d1, i1 = seeds.nearest(X, k)
    seeds.BRUTE_MAX = 0
    d2, i2 = seeds.nearest(X, k)
    assert i1.shape == (len(X), k) and np.array_equal(i1, i2) and np.allclose(d1, d2, rtol=1e-12, atol=0)
    assert i2.dtype == np.int64 and np.array_equal(i1[-25:-20, 0], np.arange(5)) and (np.diff(d1, axis=1) >= 0).all()
    d3, i3 = cKDTree(P).query(X, k=k)
    assert np.array_equal(i2, i3.reshape(len(X), k)) and np.array_equal(d2, d3.reshape(len(X), k))


def test_the_kd_tree_runs_one_openmp_thread_and_leaves_the_setting_alone():
    """pykdtree's libgomp is loaded with one thread (a started OpenMP thread pool hangs a forked child: the local
    --jobs pool forks), and OMP_NUM_THREADS is as before for the libraries loaded after it."""
    code = textwrap.dedent("""
        import os
        os.environ["OMP_NUM_THREADS"] = "7"
        import numpy as np
        from handpipe.stages import ik
        ik.kd_tree()(np.eye(3)).query(np.zeros((1, 3)), k=1)
        from threadpoolctl import threadpool_info
        gomp = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "openmp" and "pykdtree" in i["filepath"]]
        print(gomp, os.environ["OMP_NUM_THREADS"])
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    gomp, env = p.stdout.split("]")
    if gomp == "[":
        pytest.skip("this pykdtree build has no OpenMP runtime of its own (its wheels have one on Linux)")
    assert gomp == "[1" and env.strip() == "7", p.stdout


def test_seed_samples_with_their_kd_tree_pickle_for_the_workers():
    """A hand model goes to the --jobs workers pickled, its cached seed samples with it: the KD-tree (which does not
    pickle) is left behind and built again there, with the same answers."""
    import pickle

    rng = np.random.default_rng(5)
    seeds = ik._Seeds(np.zeros((500, 4)), rng.normal(size=(500, 3)))
    seeds.BRUTE_MAX = 0
    X = rng.normal(size=(50, 3))
    before = seeds.nearest(X, 2)
    assert seeds._tree is not None
    again = pickle.loads(pickle.dumps(seeds))
    after = again.nearest(X, 2)
    assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1])


def _keypoint_file(h, tmp_path, n=40, wrist=(0.0, 0.0, 0.0)):
    """A 21-keypoint CSV (no sample column: a keypoints table has frames) whose tips are dexmart's fingertips."""
    q = h.random_path(n, 4, 11)
    t = h.fingertips(q)
    d = {"subject": ["S1"] * n, "trial": ["t1"] * n, "frame": np.arange(n)}
    for k in rt.keypoint_names():
        finger, _, part = k.partition("_")
        p = t[:, h.fingers.index(finger)] if part == "tip" and finger in h.fingers else np.zeros((n, 3)) + 0.02
        if k == "wrist":
            p = np.zeros((n, 3)) + np.asarray(wrist)
        for j, a in enumerate("xyz"):
            d[f"{k}_{a}"] = p[:, j]
    return _csv(tmp_path / "kp.csv", d)


def _csv(path, data):
    pd.DataFrame(data).to_csv(path, index=False)
    return path


def test_keypoints_file_without_a_dataset_as_the_docs_show_it(run_cli, tmp_path):
    h = load_hand("dexmart")
    kp = _keypoint_file(h, tmp_path)
    code, out, err = run_cli("fit", "retarget", "--keypoints", str(kp), "--robot", "dexmart", "--objective", "vector",
                             "--out", str(tmp_path / "ds"), "--align", "none", "--no-scale")
    assert code == 0, err
    assert len(io.read_table(tmp_path / "ds" / "retarget" / "dexmart.parquet")) == 40
    code, out, err = run_cli("fit", "retarget", "--keypoints", str(kp), "--robot", "dexmart")
    assert code == 1 and "--keypoints without --in: expected --out DATASET" in err
    code, out, err = run_cli("fit", "retarget", "--robot", "dexmart", "--out", str(tmp_path / "ds"))
    assert code == 1 and "expected --in DATASET, --fingertips FILE or --keypoints FILE" in err
    code, out, err = run_cli("fit", "retarget", "--keypoints", str(kp), "--robot", "dexmart", "--method", "joint-map",
                             "--out", str(tmp_path / "ds"))
    assert code == 1 and "not --keypoints" in err


def _subjects_csv(tmp_path, rows):
    return _csv(tmp_path / "subjects.csv", rows)


def test_a_subjects_table_in_millimetres_or_with_two_sets_of_lengths_is_refused(run_cli, tmp_path):
    h = load_hand("dexmart")
    kp = _keypoint_file(h, tmp_path)
    ok = {"subject": "S1", **{f"{f}_length_m": L for f, L in zip(rt.HUMAN_FINGERS_ORDER, (0.115, 0.165, 0.17, 0.16, 0.14))}}
    cases = [
        ([{**ok, "index_length_m": 165.0}], "expected finger lengths in metres (0.02-0.4 m), found index_length_m 165 "
                                              "for subject S1 (millimetres? divide by 1000)"),
        ([ok, {**ok, "ring_length_m": 0.18}], "expected one set of finger lengths per subject, found subject S1 on lines 2 "
                                               "and 3 with different lengths"),
        ([{"subject": "S1", "hand": "right"}], "expected finger length columns thumb_length_m"),
        ([{**ok, "thumb_length_m": -0.1}], "found thumb_length_m -0.1 for subject S1"),
    ]
    for rows, msg in cases:
        code, out, err = run_cli("fit", "retarget", "--keypoints", str(kp), "--robot", "dexmart", "--out",
                                 str(tmp_path / "ds"), "--subjects", str(_subjects_csv(tmp_path, rows)))
        assert code == 1 and msg in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "ds" / "retarget").exists()
    # a missing length and a subject the table lacks: warnings that say what stays unscaled
    code, out, err = run_cli("fit", "retarget", "--keypoints", str(kp), "--robot", "dexmart", "--out", str(tmp_path / "ds"),
                             "--subjects", str(_subjects_csv(tmp_path, [{**ok, "ring_length_m": None}, ok | {"subject": "S2"}])))
    assert code == 0, err
    assert "no ring_length_m for subject(s) S1: that finger keeps the model's length" in err
    code, out, err = run_cli("fit", "retarget", "--keypoints", str(kp), "--robot", "dexmart", "--out", str(tmp_path / "ds2"),
                             "--subjects", str(_subjects_csv(tmp_path, [ok | {"subject": "S2"}])))
    assert code == 0 and "subject S1: no finger lengths (subjects table or open-hand frames): robot not scaled" in err


def test_hand_flags_name_themselves_and_tips_are_for_urdf_hands(run_cli, tmp_path):
    h = load_hand("dexmart")
    kp = _keypoint_file(h, tmp_path)
    base = ("fit", "retarget", "--keypoints", str(kp), "--out", str(tmp_path / "ds"))
    code, out, err = run_cli(*base, "--robot", "dexmrt")
    assert code == 1 and "--robot 'dexmrt': expected a shipped hand (dexco, dexmart" in err and ".urdf" in err
    code, out, err = run_cli(*base, "--robot", "dexmart", "--align", "humn24")
    assert code == 1 and "--align 'humn24': expected a shipped hand" in err and "auto / none" in err
    code, out, err = run_cli(*base, "--robot", "dexmart", "--tips", "thumb=foo")
    assert code == 1 and "--tips: fingertip links name links of a URDF hand, found --robot dexmart" in err
    cfg = tmp_path / "tips.yaml"
    cfg.write_text("tips: {thumb: foo}\n")
    code, out, err = run_cli(*base, "--robot", "dexmart", "--config", str(cfg))
    assert code == 1 and "field tips: expected no tips for dexmart" in err
    cfg.write_text("dexpilot: {fingers: [index, thumb]}\n")
    code, out, err = run_cli(*base, "--robot", "dexmart", "--config", str(cfg), "--objective", "dexpilot")
    assert code == 1 and "field dexpilot.fingers: expected 2 to 5 distinct fingers of dexmart" in err and "thumb first" in err
    assert not (tmp_path / "ds" / "retarget").exists()


def test_tips_in_a_config_file_choose_the_urdf_fingertips(run_cli, tmp_path, shared_data):
    urdf = shared_data / "dex-urdf" / "allegro_hand" / "allegro_hand_right.urdf"
    h = load_hand(str(urdf))
    q = h.random_path(30, 4, 3)
    t = h.fingertips(q)
    tips = _tips_csv(tmp_path / "tips.csv", h, t)
    cfg = tmp_path / "c.yaml"
    # index and middle swapped (the targets are the proposal's): the table records the config's links
    cfg.write_text("tips: {index: link_7.0_tip, middle: link_3.0_tip}\n")
    code, out, err = run_cli("fit", "retarget", "--fingertips", str(tips), "--robot", str(urdf), "--config", str(cfg),
                             "--out", str(tmp_path / "ds"), "--align", "none", "--no-scale")
    assert code == 0, err
    meta = io.table_metadata(tmp_path / "ds" / "retarget" / "allegro_hand_right.parquet")
    assert meta["extra"]["tips"]["index"] == "link_7.0_tip" and meta["extra"]["tips"]["middle"] == "link_3.0_tip"
    cfg.write_text("tips: {index: link_7.0_tip}\n")   # middle keeps the proposed link_7.0_tip: one link, two fingers
    code, out, err = run_cli("fit", "retarget", "--fingertips", str(tips), "--robot", str(urdf), "--config", str(cfg),
                             "--out", str(tmp_path / "ds2"), "--align", "none", "--no-scale")
    assert code == 1 and "field tips" in err and "'link_7.0_tip' for both index and middle" in err


def test_keypoints_in_camera_coordinates_are_refused_naming_the_row(run_cli, tmp_path):
    kp = _keypoint_file(load_hand("dexmart"), tmp_path, wrist=(0.02, 0.05, 0.43))
    code, out, err = run_cli("fit", "retarget", "--keypoints", str(kp), "--robot", "dexmart", "--objective", "vector",
                             "--out", str(tmp_path / "ds"))
    assert code == 1 and f"{kp}:2: expected keypoints in the hand frame (wrist at the origin), found the wrist 433 mm" in err
    assert "handpipe ingest keypoints" in err and not (tmp_path / "ds" / "retarget").exists()
