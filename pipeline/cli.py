"""The ``handpipe`` command line: ``ingest``, ``fit``, ``report`` (+ ``simulate``, ``hands``, ``catalog``).

Commands only parse options, call stages through the runner and print; every
``HandpipeError`` becomes one line on stderr and exit code 1.
"""
from __future__ import annotations

import importlib
import sys
from pathlib import Path
from typing import Optional

import typer

try:  # typer >= 0.29 ships its own copy of click
    from typer._click.exceptions import ClickException
except ImportError:  # pragma: no cover - older typer uses click itself
    from click.exceptions import ClickException

from . import config as config_mod
from . import ui
from handpipe.schemas import SchemaError

from .errors import HandpipeError

app = typer.Typer(
    name="handpipe",
    help="Human grasp datasets: CyberGlove and RGB-D ingest, retargeting onto robot hands, "
         "postural synergies and simplified hand models, as Parquet tables and Rerun recordings.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)
ingest_app = typer.Typer(help="Turn raw recordings (CyberGlove logs, RGB-D frames) into dataset tables.", no_args_is_help=True)
fit_app = typer.Typer(help="Fit models on dataset tables: retargeting, workspace, synergies, simplified hand models.", no_args_is_help=True)
report_app = typer.Typer(help="Report a dataset: dataset card, Rerun recording, static HTML report.", no_args_is_help=True)
app.add_typer(ingest_app, name="ingest")
app.add_typer(fit_app, name="fit")
app.add_typer(report_app, name="report")

GROUPS = {"app": app, "ingest": ingest_app, "fit": fit_app, "report": report_app}

# Each feature registers its commands in its own module: register(GROUPS).
FEATURE_MODULES = (
    "cmd_catalog",
    "cmd_glove",
    "cmd_rgbd",
    "cmd_hands",
    "cmd_retarget",
    "cmd_synergies",
    "cmd_simulate",
    "cmd_report",
)


def _register_features() -> None:
    for name in FEATURE_MODULES:
        modname = f"handpipe.pipeline.{name}"
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as e:
            if e.name == modname:  # feature not built yet
                continue
            raise
        mod.register(GROUPS)


@app.callback()
def _main(
    ctx: typer.Context,
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Only print errors and final results."),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Print details of every step."),
    config: Optional[Path] = typer.Option(None, "--config", help="Study config (TOML); default: ./handpipe.toml if present. Flags override it."),
) -> None:
    ui.set_level(quiet, verbose)
    cfg_path = config_mod.find_config(config)
    cfg = config_mod.apply_runner_section(config_mod.load_config(cfg_path), cfg_path)
    if cfg:
        ui.detail(f"config: {cfg_path}")
        ctx.default_map = {**(ctx.default_map or {}), **config_mod.to_default_map(cfg, ctx.command, ctx)}
    ctx.obj = {"config_path": cfg_path, "config": cfg}


_register_features()


def _print_error(e: Exception) -> None:
    # one line, no markup interpretation of paths/brackets in the message
    msg = " ".join(str(e).split())
    ui.console.print("[red]error:[/red] ", end="")
    ui.console.print(msg, markup=False, highlight=False, soft_wrap=True)


def main(argv: list[str] | None = None) -> int:
    """Console-script entry point."""
    try:
        app(args=argv, standalone_mode=False)
    except HandpipeError as e:
        _print_error(e)
        return e.exit_code
    except SchemaError as e:  # a table that does not match its schema is a user-facing error too
        _print_error(e)
        return 1
    except typer.Abort:
        ui.console.print("aborted")
        return 130
    except KeyboardInterrupt:
        ui.console.print("interrupted: no partial outputs were kept")
        return 130
    except typer.Exit as e:
        return e.exit_code
    except ClickException as e:
        e.show()
        return e.exit_code
    return 0


if __name__ == "__main__":
    sys.exit(main())
