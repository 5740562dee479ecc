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


# a path inside a dataset's snapshot store (a table read through the snapshot the command pinned, pipeline/snapshot.py)
_STORE_PATH = re.compile(r"(?P<root>[^\s:'\"(]*?)/\.handpipe/(?:objects|snapshots)/[^/\s:'\"]+/")


def dataset_paths(msg: str) -> str:
    """``msg`` with every snapshot-store path mapped back to the dataset path the user knows:
    ``/abs/DS/.handpipe/objects/<run>/glove`` → ``DS/glove`` (relative to the working directory when inside it)."""
    import os

    def shown(m: re.Match) -> str:
        root = m.group("root")
        if os.path.isabs(root):
            try:
                rel = os.path.relpath(root)
                root = rel if not rel.startswith("..") else root
            except ValueError:
                pass
        return root + "/"
    return _STORE_PATH.sub(shown, msg)


def cli_message(e: BaseException) -> str:
    """The error's message as one line, the parameters it names (``error.param``: one name or a tuple)
    shown as flags: ``n_components=30`` → ``--components=30``, `` `joints` `` → ``--joints``; paths into a dataset's
    snapshot store shown as the dataset paths (``dataset_paths``)."""
    msg = " ".join(str(e).split())
    if not getattr(e, "store_paths", False):   # (an error about the store itself names its real paths)
        msg = dataset_paths(msg)
    params = getattr(e, "param", None) or ()
    for p in (params,) if isinstance(params, str) else params:
        flag = flag_for(p)
        msg = re.sub(rf"(?<![\w`-]){re.escape(p)}(?==)", flag, msg).replace(f"`{p}`", flag)
    return msg
