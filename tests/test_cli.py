"""CLI contract: help everywhere, one-line errors with exit 1, study config with flag override."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd

from handpipe.pipeline import cli, runner


def _walk(cmd, path: tuple[str, ...] = ()):
    yield path, cmd
    if hasattr(cmd, "commands"):
        for name in cmd.commands:
            yield from _walk(cmd.commands[name], path + (name,))


def test_help_on_every_command(run_cli):
    root = cli.root_command()
    paths = [p for p, _ in _walk(root)]
    assert ("ingest",) in paths and ("fit",) in paths and ("report",) in paths
    for path, cmd in _walk(root):
        code, out, err = run_cli(*path, "--help")
        assert code == 0, (path, err)
        assert "Usage" in out, path
        if not hasattr(cmd, "commands"):
            # every option documents itself
            for p in cmd.params:
                if getattr(p, "param_type_name", "") == "option" and not p.hidden:
                    assert p.help, f"handpipe {' '.join(path)} {p.opts[0]} has no help text"


def test_console_script_installed():
    exe = Path(sys.executable).with_name("handpipe")
    r = subprocess.run([str(exe) if exe.exists() else "handpipe", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "ingest" in r.stdout


def test_errors_are_one_line_and_exit_1(run_cli, tmp_path):
    code, out, err = run_cli("report", "card", "--in", str(tmp_path / "nope"))
    assert code == 1
    lines = [l for l in err.strip().splitlines() if l.strip()]
    assert len(lines) == 1 and str(tmp_path / "nope") in lines[0] and "expected" in lines[0]


def test_usage_error_is_nonzero(run_cli):
    code, _, _ = run_cli("no-such-command")
    assert code != 0


def _dataset(tmp_path: Path) -> Path:
    ds = tmp_path / "ds"
    src = tmp_path / "x.txt"
    src.write_text("x")
    q = pd.DataFrame({"source": ["x.txt"], "line": [3], "reason": ["expected 30 fields, found 29"], "content": ["1 2"]})
    runner.run_stage("ingest.glove", ds, {}, [src], lambda: {"glove_quarantine": q})
    return ds


def test_study_config_gives_defaults_and_flags_override(run_cli, tmp_path, monkeypatch):
    ds = _dataset(tmp_path)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "handpipe.toml").write_text(f'[report.card]\nin = "{tmp_path / "missing"}"\n')
    code, _, err = run_cli("report", "card")
    assert code == 1 and "missing" in err  # the config value was used
    code, out, err = run_cli("report", "card", "--in", str(ds))
    assert code == 0, err
    assert "quarantine/glove.parquet" in out
    (tmp_path / "other.toml").write_text(f'[report.card]\nin = "{ds}"\njson = true\n')
    code, out, err = run_cli("--config", str(tmp_path / "other.toml"), "report", "card")
    assert code == 0 and '"tables"' in out


def test_study_config_typos_are_errors(run_cli, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "handpipe.toml").write_text('[report.card]\nnot-an-option = 1\n')
    code, _, err = run_cli("report", "card", "--in", str(tmp_path))
    assert code == 1 and "not-an-option" in err
    (tmp_path / "handpipe.toml").write_text('[report.nope]\nx = 1\n')
    code, _, err = run_cli("report", "card", "--in", str(tmp_path))
    assert code == 1 and "report nope" in err
    (tmp_path / "handpipe.toml").write_text('[report\n')
    code, _, err = run_cli("catalog")
    assert code == 1 and "TOML" in err
    # the errors name the config file (a value from it is no flag the user typed)
    (tmp_path / "handpipe.toml").write_text('[report.card]\nnot-an-option = 1\n')
    code, _, err = run_cli("report", "card", "--in", str(tmp_path))
    assert code == 1 and err.startswith(f"error: {tmp_path / 'handpipe.toml'}: [report.card] not-an-option"), err
    (tmp_path / "handpipe.toml").write_text('[runner]\nscheduler = "bogus"\n')
    code, _, err = run_cli("ingest", "glove", str(Path(__file__).resolve().parents[1] / "sample_data" / "glove"), "--out",
                           str(tmp_path / "ds"))
    assert code == 1 and "the study config's [runner] scheduler bogus: expected a Dask scheduler address" in err, err


def test_catalog_json_lists_every_stage(run_cli):
    import json
    code, out, _ = run_cli("catalog", "--json")
    assert code == 0
    d = json.loads(out)
    assert d["stages"]["ingest.glove"]["outputs"]["glove"] == "glove"


def test_card_reports_a_damaged_table_and_goes_on(run_cli, tmp_path):
    ds = _dataset(tmp_path)
    (ds / "glove").mkdir()
    (ds / "glove" / "part-0.parquet").write_bytes(b"PAR1 not really")
    code, out, err = run_cli("report", "card", "--in", str(ds))
    assert code == 0, err
    assert "unreadable" in out and "quarantine/glove.parquet" in out


def test_command_table_matches_the_commands():
    """pipeline/commands.py is what `handpipe --help` and completion list without importing anything: every
    row must name a real command, and every command function of a cmd module must have a row."""
    import importlib
    import inspect

    import typer

    from handpipe.pipeline import commands

    rows = commands.COMMANDS
    built = dict(_walk(cli.root_command()))
    for path, row in rows.items():
        assert path in built, f"row {path} is not reachable from the root"
        cmd = built[path]
        assert cmd.name == path[-1] and cmd.get_short_help_str(500) == row.help, path
        if isinstance(row, commands.Group):
            assert set(cmd.commands) == set(commands.children(path)) and commands.children(path), path
            continue
        obj = getattr(importlib.import_module(f"handpipe.pipeline.{row.module}"), row.attr)
        assert isinstance(obj, typer.Typer) == row.app, path
        if not row.app:
            assert inspect.unwrap(cmd.callback) is obj and obj.__doc__, f"{path}: the function's docstring is its --help"
    # every command in the built tree is declared (sub-commands of a Typer app row are declared by the app)
    for path in built:
        if path and not any(path[:k] in rows and getattr(rows[path[:k]], "app", False) for k in range(1, len(path))):
            assert path in rows, f"{path} is a command without a row in pipeline/commands.py"
    # every *_cmd function of a command module is reachable through a row
    reachable = {inspect.unwrap(c.callback) for c in built.values() if getattr(c, "callback", None)}
    for mod in sorted({r.module for r in rows.values() if isinstance(r, commands.Command)}):
        m = importlib.import_module(f"handpipe.pipeline.{mod}")
        for name, fn in inspect.getmembers(m, inspect.isfunction):
            if name.endswith("_cmd") and fn.__module__ == m.__name__:
                assert fn in reachable, f"{mod}.{name} looks like a command but no row of pipeline/commands.py reaches it"


def test_a_command_groups_summary_names_exactly_its_sub_commands(run_cli):
    """A Typer app row's summary is the app's own --help text, and the hands group's summary ("VERB ...; VERB ...")
    names each of its sub-commands and no other (it used to promise a `hands check` and leave out `add`)."""
    import importlib
    import re

    from handpipe.pipeline import commands

    for path, row in commands.COMMANDS.items():
        if isinstance(row, commands.Command) and row.app:
            app = getattr(importlib.import_module(f"handpipe.pipeline.{row.module}"), row.attr)
            assert app.info.help == row.help, path
    summary = commands.COMMANDS[("hands",)].help
    verbs = [c.split()[0] for c in summary.split(":", 1)[1].split(";")]
    assert verbs == list(dict(_walk(cli.root_command()))[("hands",)].commands), summary
    code, out, _ = run_cli("hands", "--help")
    assert code == 0 and re.search(r"\bcheck a model\b", out) is None and " add " in " ".join(out.split())


def test_help_lists_commands_without_importing_their_modules():
    code = ("import sys\nfrom handpipe.pipeline.cli import main\n"
            "for argv in (['--help'], ['fit', '--help'], ['ingest', '--help']):\n"
            "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
            "print('CMD:' + ','.join(sorted(m for m in sys.modules if m.startswith('handpipe.pipeline.cmd_'))))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "glove-calibration" in r.stdout and "retarget" in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "CMD:", r.stdout.strip().splitlines()[-1]
