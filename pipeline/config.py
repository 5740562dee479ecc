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

from pathlib import Path
from typing import Any

from .errors import HandpipeError

CONFIG_NAME = "handpipe.toml"
# ``[runner]``: settings of the stage runner rather than of one command (``scheduler = "tcp://HOST:8786"``)
RUNNER_SECTION = "runner"
RUNNER_KEYS = ("scheduler",)
RUNNER: dict[str, Any] = {}


def apply_runner_section(cfg: dict[str, Any], path: Path | None) -> dict[str, Any]:
    """Take the ``[runner]`` section out of ``cfg`` into ``RUNNER``; returns the command sections."""
    sec = cfg.get(RUNNER_SECTION)
    RUNNER.clear()
    if sec is None:
        return cfg
    if not isinstance(sec, dict) or set(sec) - set(RUNNER_KEYS):
        bad = sorted(set(sec) - set(RUNNER_KEYS)) if isinstance(sec, dict) else sec
        raise HandpipeError(f"{path}: [runner] expected only the keys {', '.join(RUNNER_KEYS)}, found {bad}")
    RUNNER.update(sec)
    return {k: v for k, v in cfg.items() if k != RUNNER_SECTION}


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
    import tomllib  # only when there is a config file (start-up time)

    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise HandpipeError(f"{path}: expected TOML, found a syntax error: {e}") from e


def to_default_map(cfg: dict[str, Any], root: Any, ctx: Any, source: Path | str = "config") -> dict[str, Any]:
    """Nested TOML tables → Click ``default_map``.

    Keys may be written as the flag (``max-bad-fraction``, ``in``) or the
    parameter name (``max_bad_fraction``); an unknown section or option is an
    error, so a typo in a study config never passes silently.
    """
    def conv(d: dict[str, Any], cmd: Any, where: str) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in d.items():
            path = f"{where}.{k}" if where else k
            if isinstance(v, dict):
                sub = cmd.get_command(ctx, k) if hasattr(cmd, "get_command") else None
                if sub is None:
                    raise HandpipeError(f"{source}: [{path}]: no such command 'handpipe {path.replace('.', ' ')}'")
                out[k] = conv(v, sub, path)
                continue
            param = _find_param(cmd, k)
            if param is None:
                opts = sorted(o for p in cmd.params for o in getattr(p, "opts", []) if o.startswith("--"))
                raise HandpipeError(f"{source}: [{where or 'handpipe'}] {k}: not an option of 'handpipe {where.replace('.', ' ')}' "
                                    f"(options: {', '.join(opts)})")
            out[param.name] = v
        return out

    return conv(cfg, root, "")


def _find_param(cmd: Any, key: str) -> Any:
    for p in getattr(cmd, "params", []):
        names = {p.name, *(o.lstrip("-") for o in getattr(p, "opts", []))}
        if key in names or key.replace("_", "-") in names or key.replace("-", "_") in names:
            return p
    return None
