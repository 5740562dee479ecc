"""Option checks shared by the commands: numbers finite and in range, said as one line naming the flag."""
from __future__ import annotations

import math

from .errors import HandpipeError

_NONFINITE = {"inf", "+inf", "-inf", "infinity", "+infinity", "-infinity", "nan", "+nan", "-nan"}


def reject_nonfinite(argv: list[str]) -> None:
    """No handpipe option takes inf or nan: refuse them before any command runs (``--rate inf``, ``--x=nan``)."""
    prev = None
    for tok in argv:
        flag, value = (tok.split("=", 1) if tok.startswith("--") and "=" in tok else (prev, tok))
        if flag and flag.startswith("-") and value.strip().lower() in _NONFINITE:
            raise HandpipeError(f"{flag}: expected a finite number, found {value!r}")
        prev = tok if tok.startswith("-") and not tok.lstrip("-").replace(".", "", 1).isdigit() else None


def positive(flag: str, v: float | None, *, allow_zero: bool = False, upper: float | None = None) -> None:
    if v is None:
        return
    ok = math.isfinite(v) and (v >= 0 if allow_zero else v > 0) and (upper is None or v <= upper)
    if not ok:
        rng = (">= 0" if allow_zero else "> 0") + (f" and <= {upper:g}" if upper is not None else "")
        raise HandpipeError(f"{flag}: expected a finite number {rng}, found {v}")


def int_range(flag: str, v: int | None, lo: int, hi: int | None = None) -> None:
    if v is None:
        return
    if v < lo or (hi is not None and v > hi):
        raise HandpipeError(f"{flag}: expected an integer {lo}" + (f" to {hi}" if hi is not None else " or more") + f", found {v}")
