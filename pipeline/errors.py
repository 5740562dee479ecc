"""The error types (defined in ``handpipe.schemas.errors``) and how the CLI names parameters.

Stages raise errors naming their parameters (``max_bad_fraction=0.3``); ``cli_message`` rewrites a
parameter named by ``error.param`` (as ``name=value``) into the command-line flag that sets it.
"""
from __future__ import annotations

import re

from handpipe.schemas.errors import HandpipeError, InputError, SchemaError, TooManyBadRows

__all__ = ["HandpipeError", "InputError", "SchemaError", "TooManyBadRows", "PARAM_FLAGS", "flag_for", "cli_message"]

# stage parameter -> CLI flag, where the flag is not the parameter with dashes
PARAM_FLAGS: dict[str, str] = {
    "n_components": "--components",
    "rank_n_components": "--rank-components",
    "rank_method": "--rank-method",
    "tips": "--tips",
    "layout": "--layout",
    "rate_hz": "--rate",
    "var": "--var",
}


def flag_for(param: str) -> str:
    """The command-line flag that sets stage parameter ``param``."""
    return PARAM_FLAGS.get(param, "--" + param.replace("_", "-"))


def cli_message(e: BaseException) -> str:
    """The error's message as one line, its parameter shown as the flag (``n_components=30`` → ``--components=30``)."""
    msg = " ".join(str(e).split())
    param = getattr(e, "param", None)
    if param:
        msg = re.sub(rf"(?<![\w-]){re.escape(param)}(?==)", flag_for(param), msg)
    return msg
