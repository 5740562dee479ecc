"""Study config: ``handpipe.toml`` (or ``--config FILE``) holds the options of every command.

Sections are the command path, options use the flag names with dashes or
underscores, e.g.::

    [ingest.glove]
    layout = "cyberglove22"
    max-bad-fraction = 0.02

    [fit.retarget]
    robot = "dexmart"
    method = "dls"

Flags given on the command line always win.  The config is applied through
Click's ``default_map``, so ``--help`` shows the study's values as defaults.
"""
from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from .errors import HandpipeError

CONFIG_NAME = "handpipe.toml"


def find_config(explicit: Path | None) -> Path | None:
    if explicit is not None:
        if not explicit.exists():
            raise HandpipeError(f"{explicit}: config file not found")
        return explicit
    p = Path.cwd() / CONFIG_NAME
    return p if p.exists() else None


def load_config(path: Path | None) -> dict[str, Any]:
    if path is None:
        return {}
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise HandpipeError(f"{path}: expected TOML, found a syntax error: {e}") from e


def to_default_map(cfg: dict[str, Any]) -> dict[str, Any]:
    """Nested TOML tables → Click default_map (option names with underscores)."""
    def conv(d: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in d.items():
            key = k.replace("-", "_")
            out[key] = conv(v) if isinstance(v, dict) else v
            if isinstance(v, dict):
                out[k] = out[key]  # sub-commands keep their dashed names
        return out
    return conv(cfg)
