"""The error types (defined in ``handpipe.schemas.errors``) and how the CLI names parameters.

Stages raise errors naming their parameters, as ``name=value`` or `` `name` `` (``max_bad_fraction=0.3``),
and list them in ``error.param``; ``cli_message`` shows each as the command-line flag that sets it.
"""
from __future__ import annotations

import re

from handpipe.schemas.errors import HandpipeError, InputError, SchemaError, TooManyBadRows

__all__ = ["HandpipeError", "InputError", "SchemaError", "TooManyBadRows", "PARAM_FLAGS", "flag_for", "cli_message"]

# stage parameter -> CLI flag, where the flag is not the parameter with dashes
PARAM_FLAGS: dict[str, str] = {
    "n_components": "--components",
    "open_posture": "--open",
    "filters": "--phase/--where",
}


def flag_for(param: str) -> str:
    """The command-line flag that sets stage parameter ``param``."""
    return PARAM_FLAGS.get(param, "--" + param.replace("_", "-"))


def cli_message(e: BaseException) -> str:
    """The error's message as one line, the parameters it names (``error.param``: one name or a tuple)
    shown as flags: ``n_components=30`` → ``--components=30``, `` `joints` `` → ``--joints``."""
    msg = " ".join(str(e).split())
    params = getattr(e, "param", None) or ()
    for p in (params,) if isinstance(params, str) else params:
        flag = flag_for(p)
        msg = re.sub(rf"(?<![\w`-]){re.escape(p)}(?==)", flag, msg).replace(f"`{p}`", flag)
    return msg
