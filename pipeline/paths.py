"""Where files named in a dataset's tables are found on disk (the stages only get the resolved paths)."""
from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Callable

from .errors import HandpipeError

# a user-given name that becomes one path component of a dataset (fit synergies/shm --name → synergies/NAME/)
NAME_RE = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,99}")
NAME_FORM = "a name of letters, digits, '_', '-' and '.' (not first, no '..'), at most 100 characters"


def check_name(value: str, flag: str) -> str:
    """``value`` if it is a safe name for one path component (``NAME_FORM``), else a one-line error naming ``flag``
    (raised before anything is written)."""
    if not NAME_RE.fullmatch(value) or ".." in value:
        raise HandpipeError(f"{flag}: expected {NAME_FORM}, found {value!r}; nothing was written")
    return value


def is_path_component(value: str) -> bool:
    """True if ``value`` names exactly one entry inside its folder: not empty, ``.``, ``..`` or hidden, no
    separator or NUL (the runner's guard on every ``{placeholder}`` of an output path)."""
    return bool(value) and not value.startswith(".") and not any(c in value for c in "/\\\0")


def source_key(path: Any) -> str:
    """How a dataset names an input file (the ``source`` of quarantine rows, the key incremental ingest
    replaces them by): its resolved absolute path, as the run fingerprints use, so the same file typed as a
    relative or an absolute path, or through a symlink, is one source."""
    return str(Path(path).resolve())


def image_bases(dataset: Any = None) -> list[Path]:
    """Folders a relative image path of the frames table is looked up in, in order: the dataset, the
    working directory, then the dataset's parent folders (tables written before `ingest rgbd` stored
    absolute paths hold paths relative to the directory the ingest ran in, often one of those)."""
    if dataset is None:
        return [Path.cwd()]
    d = Path(dataset)
    return [d, Path.cwd(), *d.resolve().parents]


def resolve_image_path(p: str, bases: list[Path]) -> Path:
    """An image path of the frames table as a file to read: absolute paths as they are (what `ingest rgbd`
    writes), relative ones in the first of ``bases`` holding them (else the path unchanged)."""
    q = Path(p)
    if q.is_absolute():
        return q
    for b in bases:
        if (b / q).is_file():
            return b / q
    return q


def image_resolver(dataset: Any = None) -> Callable[[str], Path]:
    """``resolve_image_path`` over the bases of ``dataset`` (computed once)."""
    bases = image_bases(dataset)
    return lambda p: resolve_image_path(p, bases)


def robot_source_file(src: Any, dataset: Any = None) -> Path | None:
    """The model file a retarget table's ``robot_source`` names (a URDF / model JSON the retargeting loaded),
    as a path to read — absolute as recorded, relative ones against the working directory, then the
    dataset — or None when it names a shipped model (``schemas/hands/NAME.json``) or nothing."""
    if not src or not str(src).lower().endswith((".urdf", ".xml", ".json")):
        return None
    s = str(src).replace("\\", "/")
    if s.startswith("schemas/hands/"):
        return None
    p = Path(s)
    if p.is_absolute():
        return p
    for b in [Path.cwd()] + ([Path(dataset)] if dataset is not None else []):
        if (b / p).is_file():
            return b / p
    return p


def model_file_resolver(dataset: Any = None) -> Callable[[Any], Path | None]:
    return lambda src: robot_source_file(src, dataset)


def check_out_file(path: Any, flag: str, *, suffixes: tuple[str, ...] = (), example: str = "out",
                   may_replace: Callable[[Path], bool] | None = None, exists: str = "", label: str = "") -> Path:
    """An output FILE path given by ``flag`` (``hands add --out``, ``fit compare-synergies --out``), checked before
    anything is computed or written: not an existing directory (nothing inside one is touched), one of
    ``suffixes``, in an existing directory, and not an existing file unless ``may_replace(path)`` says it is this
    command's own earlier output.  ``exists``: the message for a file that may not be replaced; ``label``: how
    messages name the path (default ``FLAG PATH``)."""
    p = Path(path)
    label = label or f"{flag} {p}"
    if p.is_dir():
        raise HandpipeError(f"{label}: is a directory, expected a file path (e.g. {flag} {p / example}); nothing was written")
    if suffixes and p.suffix.lower() not in suffixes:
        raise HandpipeError(f"{label}: expected a {' or '.join(suffixes)} file path, found a {p.suffix or 'name without suffix'} "
                            f"(e.g. {flag} {p.with_name(p.stem + suffixes[0])}); nothing was written")
    if not p.parent.is_dir():
        raise HandpipeError(f"{label}: directory {p.parent} does not exist; expected {flag} in an existing directory "
                            "(create it first)")
    if (p.exists() or p.is_symlink()) and not (may_replace is not None and may_replace(p)):
        raise HandpipeError(exists or f"{label}: a file exists there; expected a new file path (nothing was written)")
    return p
