"""`handpipe --help`, every command's --help and shell completion start without the heavy libraries.

The start-up time itself is measured by bench/bench_startup.py; this checks the import graph, which is
what makes it fast: the libraries are imported inside the commands that compute.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

HEAVY = ("numpy", "pandas", "pyarrow", "open3d", "rerun", "matplotlib", "scipy", "sklearn", "cv2", "yourdfpy", "h5py", "distributed")

# In one fresh interpreter: build the CLI, print the help of the app, of every group and of every command,
# then report which heavy libraries got imported. Imports are cumulative, so none at the end means none for
# any of them.
PROBE = r"""
import contextlib, io, json, sys
from handpipe.pipeline import cli

root = cli.root_command()
paths = []
def walk(cmd, path):   # builds every command (imports every command module), as --help of each does
    paths.append(path)
    for name in sorted(getattr(cmd, "commands", {})):
        walk(cmd.commands[name], path + [name])
walk(root, [])
codes = {}
for p in paths:
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        codes[" ".join(p)] = cli.main(p + ["--help"])
print(json.dumps({"codes": codes, "heavy": sorted(m for m in HEAVY if m in sys.modules)}))
"""


def _run(code: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", f"HEAVY = {HEAVY!r}\n" + code], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, timeout=300)


def test_every_help_starts_without_heavy_libraries():
    r = _run(PROBE)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    codes = out["codes"]
    # the walk reached the whole tree (so the check below is not vacuous) and every help answered
    assert {"", "ingest", "fit", "report", "ingest glove", "ingest rgbd", "fit retarget", "fit synergies"} <= set(codes)
    assert len(codes) >= 15 and set(codes.values()) == {0}, codes
    assert out["heavy"] == [], f"--help imported {out['heavy']}: import them inside the command that computes"


def test_shell_completion_starts_without_heavy_libraries():
    code = ("import sys\nfrom handpipe.pipeline.cli import main\n"
            "try:\n    main([])\nexcept SystemExit:\n    pass\n"
            "print('HEAVY:' + ','.join(m for m in HEAVY if m in sys.modules))")
    r = _run(code, {"_HANDPIPE_COMPLETE": "complete_bash", "COMP_WORDS": "handpipe fit re", "COMP_CWORD": "2"})
    assert "retarget" in r.stdout, r.stdout + r.stderr[-1000:]
    heavy = r.stdout.strip().splitlines()[-1]
    assert heavy == "HEAVY:", heavy


def test_a_command_still_imports_what_it_needs(tmp_path):
    """The lazy imports are real imports: a command that computes runs (and loads pandas/pyarrow then)."""
    code = ("import sys\nfrom handpipe.pipeline.cli import main\n"
            "rc = main(['catalog', '--json'])\n"
            "print('RC:%d' % rc)")
    r = _run(code)
    assert "RC:0" in r.stdout, r.stdout[-1000:] + r.stderr[-1000:]


# A command that computes, in a fresh interpreter: which BLAS thread counts numpy's OpenBLAS got
BLAS_PROBE = r"""
import contextlib, io, json
from handpipe.pipeline import cli
with contextlib.redirect_stdout(io.StringIO()):
    cli.main(["catalog", "--json"])
import numpy  # noqa: F401  (loaded after the entry point has run, as in every command that computes)
from threadpoolctl import threadpool_info
print(json.dumps(sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})))
"""


def test_commands_run_blas_single_threaded_unless_the_user_sets_its_threads():
    # handpipe parallelises by partition processes: OpenBLAS's spare threads only spun (0.2 s of CPU per command)
    clean = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")}
    r = subprocess.run([sys.executable, "-c", BLAS_PROBE], capture_output=True, text=True, env=clean, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1]) == [1]
    r = subprocess.run([sys.executable, "-c", BLAS_PROBE], capture_output=True, text=True, timeout=300,
                       env={**clean, "OPENBLAS_NUM_THREADS": "2"})
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1]) == [2]


# The process's own command (no argv: what the console script runs) leaves its objects out of the interpreter's
# final garbage collection; a call with an argv (tests, embedding) leaves the collector alone.
FREEZE_PROBE = r"""
import atexit, contextlib, gc, io, sys
from handpipe.pipeline import cli
sys.argv = ["handpipe", "catalog", "--json"]
argv = None if sys.argv and "{mode}" == "entry" else ["catalog", "--json"]
with contextlib.redirect_stdout(io.StringIO()):
    rc = cli.main(argv)
print("RC", rc, "FROZEN", gc.get_freeze_count())
"""


def test_the_process_command_skips_the_final_garbage_collection():
    counts = {}
    for mode in ("entry", "argv"):
        r = _run(FREEZE_PROBE.replace("{mode}", mode))
        words = r.stdout.split()
        assert words[:2] == ["RC", "0"], r.stdout + r.stderr[-1000:]
        counts[mode] = int(words[-1])
    # the collector walked pandas', scipy's and typer's objects for 0.13 s of a 0.9 s command before exit
    assert counts["entry"] > 10_000 and counts["argv"] == 0, counts


# A command that computes, given a path argument, a Path option, a str option, numbers and a flag
PLAIN_PROBE = r"""
import json, sys
from handpipe.pipeline import cli
rc = cli.main(["-q", "ingest", "glove", sys.argv[1], "--out", sys.argv[2], "--subject", "S1", "--chunk-mb", "0.1",
               "--jobs", "1", "--force"])
print(json.dumps({"rc": rc, "pydantic": "pydantic" in sys.modules, "rich": "rich" in sys.modules}))
"""


def test_commands_convert_their_options_without_pydantic_and_print_plainly(tmp_path):
    """typer converts each value through pydantic (0.06-0.08 s of every command to import it and build the
    adapters); handpipe's str, Path, list, flag and number parameters are converted plainly, with the same
    results (the errors of numbers, ranges and paths are the commands' own: tests/test_options.py).  Results
    printed to a pipe are plain lines, not wrapped at 80 columns by rich (which is not imported for them)."""
    from datetime import datetime

    import numpy as np

    from handpipe.pipeline import io
    from handpipe.stages.glove import formats as F
    from handpipe.stages.glove.layouts import load_layout

    lay = load_layout("cyberglove22")
    slots = np.zeros((200, 23))
    slots[:, lay.active_slots] = 0.1
    src = tmp_path / "01_ex01-rad-001-grasp-su01.txt"
    F.write_graspdb(src, slots, np.arange(200) * 0.01, datetime(2020, 1, 1))
    r = subprocess.run([sys.executable, "-c", PLAIN_PROBE, str(src), str(tmp_path / "ds")], capture_output=True,
                       text=True, timeout=300)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out == {"rc": 0, "pydantic": False, "rich": False}, (out, r.stderr[-1000:])
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("dataset: "))
    assert len(line) > 80 and line.endswith("manifest.json)"), r.stdout
    g = io.read_table(tmp_path / "ds" / "glove")
    assert len(g) == 200 and set(g.subject) == {"S1"}
