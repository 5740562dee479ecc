"""GraspDB14 text: ``YYYY MM DD hh mm ss.sssss switch`` + 23 angles (CyberGlove slot order), fixed width.

A vectorised fixed-width decoder works on the raw bytes (``np.frombuffer`` -> ``(n, line_len)`` -> digit
arithmetic) and checks the fixed-width assumption per chunk; any line that breaks it goes through the
general tokenizer, which reports ``file:line`` problems.  Also the interval-annotation sidecar
(``*_annot-.txt``) and the writers the simulator uses (``write_graspdb``, ``write_graspdb_annotations``).
"""
from __future__ import annotations

import io
import os
import re
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from handpipe.schemas.errors import InputError

from .records import N_SLOTS, BadRow, RawRecording, _Bounded, _content, _split_lines

# byte layout of one line (0-based): "YYYY MM DD hh mm ss.fffff S" then 23 x " ±d.ddddd"
_DATE_FIELDS = ((0, 4), (5, 2), (8, 2), (11, 2), (14, 2), (17, 2))   # (start, width): Y M D h m s
_FRAC = (20, 5)
_SWITCH = 26
_VAL0 = 27
_VAL_W = 9
_CONTENT_LEN = _VAL0 + _VAL_W * N_SLOTS                              # 234 (without trailing space / EOL)


def _template() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Positions of fixed characters (with their values), digits, and signs of one line."""
    fixed_pos, fixed_val, digit_pos, sign_pos = [], [], [], []
    for s, w in _DATE_FIELDS:
        digit_pos += range(s, s + w)
    for p in (4, 7, 10, 13, 16, 25):
        fixed_pos.append(p)
        fixed_val.append(32)
    fixed_pos.append(19)
    fixed_val.append(46)
    digit_pos += range(_FRAC[0], _FRAC[0] + _FRAC[1])
    digit_pos.append(_SWITCH)
    for k in range(N_SLOTS):
        b = _VAL0 + _VAL_W * k
        fixed_pos += [b, b + 3]
        fixed_val += [32, 46]
        sign_pos.append(b + 1)
        digit_pos += [b + 2] + list(range(b + 4, b + 9))
    return (np.array(fixed_pos), np.array(fixed_val, dtype=np.uint8), np.array(digit_pos), np.array(sign_pos))


_FIXED_POS, _FIXED_VAL, _DIGIT_POS, _SIGN_POS = _template()


def _days_from_civil(y: np.ndarray, m: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Days since 1970-01-01 of a proleptic Gregorian date (vectorised; H. Hinnant's algorithm)."""
    y = y - (m <= 2)
    era = np.floor_divide(y, 400)
    yoe = y - era * 400
    mp = (m + 9) % 12
    doy = (153 * mp + 2) // 5 + d - 1
    doe = yoe * 365 + yoe // 4 - yoe // 100 + doy
    return era * 146097 + doe - 719468


@dataclass
class _GraspdbChunk:
    values: np.ndarray      # (n, 23) float64 rad
    ticks: np.ndarray       # (n,) int64 time in 1e-5 s since 1970
    switch: np.ndarray      # (n,) int8
    line: np.ndarray        # (n,) int64 1-based line numbers
    bad: list[BadRow]
    n_rows: int             # data rows seen in this chunk (kept + bad)
    data_index: np.ndarray  # (n,) int64 0-based data row of each kept row
    n_lines: int = 0        # physical lines in the block (for line numbering of the next block)
    n_bytes: int = 0        # bytes of the file in the block (progress)


_U = np.uint64
_Z_SD = _U(0x300030)                    # ... replaced by '0' for the digit check
_C30 = _U(0x3030303030303030)
_C46, _C80 = _U(0x4646464646464646), _U(0x8080808080808080)
_C30_D, _C46_D = _U(0x3030303030003000), _U(0x4646464646004600)   # ... without the sign and '.' bytes
_M8, _M32 = _U(0x00FF00FF00FF00FF), _U(0x000000FF000000FF)
_K1, _K2 = _U(100 + (100000 << 32)), _U(1 + (10000 << 32))
_SCALE = np.array([1e5, -1e5])   # divide: int / 1e5 is the correctly rounded decimal
_SUB = 1024                              # lines per SWAR step: temporaries stay in L2 cache
_SUB_MT = 4096                           # ... on 2 threads: longer numpy calls, less GIL hand-over
_SD = _U(0xFF00FF)                       # sign (byte 0) and '.' (byte 2) of a field
_POS_W, _NEG_W = _U(0x2E0020), _U(0x2E002D)   # ... as " d." and "-d."


_scratch = __import__("threading").local()


def _scratch_arrays(m: int) -> tuple[np.ndarray, ...]:
    """Per-thread reusable work arrays (fresh temporaries would page-fault on every call)."""
    ws = getattr(_scratch, "w", None)
    if ws is None:
        k = max(_SUB, _SUB_MT)
        ws = _scratch.w = (tuple(np.empty((k, N_SLOTS), dtype=np.uint64) for _ in range(4))
                           + tuple(np.empty((k, N_SLOTS), dtype=bool) for _ in range(3))
                           + (np.empty((k, N_SLOTS)),))
    return tuple(a[:m] for a in ws)


def _swar_combine(z: np.ndarray, t: np.ndarray) -> np.ndarray:
    """In place: uint64 words of 8 digit-value bytes, byte 2 (the '.') zero — an angle field "±d.ddddd"
    (sign byte zero too) or the seconds "ss.fffff" — → the integer of bytes 0-1 · 1e5 + bytes 3-7 in
    ``z``; ``t`` is scratch of the same shape.  Shared by the angle and the time decoders."""
    np.multiply(z, _U(10), out=t)          # pairs of bytes -> 16-bit lanes
    z >>= _U(8)
    z += t
    z &= _M8
    np.right_shift(z, _U(16), out=t)       # lanes -> d0*1e5 + d1*1e4 + d2d3*100 + d4d5
    t &= _M32
    t *= _K2
    z &= _M32
    z *= _K1
    z += t
    z >>= _U(32)
    return z


def _swar_values(buf, n: int, off: int, L: int, out: np.ndarray) -> np.ndarray | None:
    """Decode the 23 angle fields of ``n`` (<= max(_SUB, _SUB_MT)) lines at byte ``off`` into ``out`` (n, 23).

    Each field " ±d.ddddd" is read as one little-endian uint64 (sign, d, '.', 5
    digits) and parsed with SIMD-within-a-register arithmetic; returns None when
    every field is well formed, else a per-line ok mask.
    """
    x = np.ndarray((n, N_SLOTS), dtype="<u8", buffer=buf, offset=off + _VAL0 + 1, strides=(L, _VAL_W))
    z, e, t, w, neg, fix, sep_ok, sc = _scratch_arrays(n)
    np.bitwise_and(x, _SD, out=w)          # sign and '.' ...
    np.bitwise_xor(x, w, out=z)            # ... and the digits
    np.equal(w, _NEG_W, out=neg)
    np.equal(w, _POS_W, out=fix)
    fix |= neg                             # sign is ' ' or '-', and the '.' is there
    sep = np.ndarray((n, N_SLOTS), dtype=np.uint8, buffer=buf, offset=off + _VAL0, strides=(L, _VAL_W))
    np.equal(sep, 32, out=sep_ok)
    fix &= sep_ok
    np.add(z, _C46_D, out=e)               # a digit byte > '9' sets its top bit here ...
    z -= _C30_D                            # ... one < '0' sets it here (digit values otherwise)
    e |= z                                 # (sign and '.' bytes are 0 in z and in the constants)
    _swar_combine(z, t)
    np.take(_SCALE, neg.view(np.uint8), out=sc)
    np.divide(z.view(np.int64), sc, out=out)   # < 2**63: the signed conversion is the faster one
    if (int(np.bitwise_or.reduce(e, axis=None)) & int(_C80)) == 0 and fix.all():
        return None
    e &= _C80
    return (e == 0).all(axis=1) & fix.all(axis=1)


def _decode_fixed_block(buf, n: int, L: int, values: np.ndarray, pool=None,
                        tail: bytes = b"") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decode ``n`` fixed-width lines of length ``L`` from ``buf``; fills ``values``; returns ticks, switch, ok.

    ``tail``: the bytes every line has between its last angle and the LF (checked per line).

    With a ``pool`` (2 threads) the lines are split into two halves, each decoded in
    sub-blocks by one thread (numpy releases the GIL inside its loops; the sub-blocks
    are longer there: with short calls the two threads mostly wait for the GIL)."""
    ticks = np.empty(n, dtype=np.int64)
    sw = np.empty(n, dtype=np.int8)
    ok = np.ones(n, dtype=bool)

    def run(lo: int, hi: int, step: int) -> None:
        for s in range(lo, hi, step):
            m = min(step, hi - s)
            r = _swar_values(buf, m, s * L, L, values[s:s + m])
            if r is not None:
                ok[s:s + m] &= r
        _decode_head(buf, lo, hi, L, ticks, sw, ok, tail)

    if pool is not None and n > 2 * _SUB_MT:
        half = (n // 2 // _SUB_MT) * _SUB_MT
        list(pool.map(lambda ab: run(*ab, _SUB_MT), ((0, half), (half, n))))
    else:
        run(0, n, _SUB)
    return ticks, sw, ok


_HEAD_SUB = 16384                       # lines per head step (the (m, 4) words stay in L2)
_NOT_DOT2 = ~_U(0xFF0000)               # "ss.fffff": everything but the '.' (byte 2)
_Z_DOT2 = _U(0x300000)


def _decode_head(buf, lo: int, hi: int, L: int, ticks: np.ndarray, sw: np.ndarray, ok: np.ndarray,
                 tail: bytes = b"") -> None:
    """Date, time and switch of lines ``lo:hi`` (first 32 bytes of each line) into ``ticks``, ``sw``, ``ok``.

    Digits and fixed characters are checked with the SWAR test of the angle fields;
    "ss.fffff" (bytes 17..24) is one uint64 decoded like an angle field; the
    "YYYY MM DD hh mm" prefix (bytes 0..15) only changes once a minute, so it is
    decoded (and range-checked) once per run of identical prefixes."""
    n = hi - lo
    if n <= 0:
        return
    for s in range(lo, hi, _HEAD_SUB):
        m = min(_HEAD_SUB, hi - s)
        off = s * L
        w = np.ndarray((m, 4), dtype="<u8", buffer=buf, offset=off, strides=(L, 8)).copy()   # aligned: faster ops
        z = w & _HEAD_KEEP
        z |= _HEAD_ZERO                     # non-digit bytes -> '0' ...
        e = z + _C46
        z -= _C30
        e |= z
        e &= _C80                           # ... digits checked like the angle fields
        np.bitwise_xor(w, _HEAD_TMPL, out=z)
        z &= _HEAD_FIX                      # spaces and '.' where the layout has them
        e |= z
        okb = ok[s:s + m]
        if np.bitwise_or.reduce(e, axis=None) != 0:
            okb &= (e == 0).all(axis=1)
        okb &= np.ndarray((m,), dtype=np.uint8, buffer=buf, offset=off + L - 1, strides=(L,)) == 10
        if len(tail) == 1:
            okb &= np.ndarray((m,), dtype=np.uint8, buffer=buf, offset=off + _CONTENT_LEN, strides=(L,)) == tail[0]
        elif tail:
            okb &= (np.ndarray((m, len(tail)), dtype=np.uint8, buffer=buf, offset=off + _CONTENT_LEN, strides=(L, 1))
                    == np.frombuffer(tail, np.uint8)).all(axis=1)
        # seconds and fraction: ticks within the minute
        x = np.ndarray((m,), dtype="<u8", buffer=buf, offset=off + 17, strides=(L,))
        z = x & _NOT_DOT2
        z |= _Z_DOT2
        z -= _C30
        _swar_combine(z, np.empty_like(z))
        tk = ticks[s:s + m]
        tk[:] = z.view(np.int64)
        okb &= tk < 6_100_000               # ss < 61
        # switch digit
        np.subtract(np.ndarray((m,), dtype=np.uint8, buffer=buf, offset=off + _SWITCH, strides=(L,)), np.uint8(48),
                    out=sw[s:s + m].view(np.uint8))
        # date, hour and minute: once per run of identical 16-byte prefixes
        w0, w1 = w[:, 0], w[:, 1]
        ch = w0[1:] != w0[:-1]
        ch |= w1[1:] != w1[:-1]
        st = np.flatnonzero(ch)
        st += 1
        st = np.concatenate([[0], st])
        hd = np.ndarray((m, 16), dtype=np.uint8, buffer=buf, offset=off, strides=(L, 1))[st].astype(np.int64)
        hd -= 48

        def num(s0: int, wd: int, hd: np.ndarray = hd) -> np.ndarray:
            v = hd[:, s0].copy()
            for p in range(s0 + 1, s0 + wd):
                v *= 10
                v += hd[:, p]
            return v

        y, mo, dd, hh, mi = (num(s0, wd) for s0, wd in _DATE_FIELDS[:5])
        rok = (mo >= 1) & (mo <= 12) & (dd >= 1) & (dd <= 31) & (hh < 24) & (mi < 60)
        minute = ((_days_from_civil(y, mo, dd) * 24 + hh) * 60 + mi) * 6_000_000
        if len(st) == 1:
            tk += minute[0]
            if not rok[0]:
                okb[:] = False
        else:
            cnt = np.diff(np.append(st, m))
            tk += np.repeat(minute, cnt)
            if not rok.all():
                okb &= np.repeat(rok, cnt)


def _head_tables() -> tuple[np.ndarray, ...]:
    """uint64 masks over bytes 0..31 of a line: digit bytes kept (others become '0'), and the
    fixed characters with their values (bytes 27..31 belong to the first angle: ignored here)."""
    keep = np.zeros(32, dtype=np.uint8)
    fix = np.zeros(32, dtype=np.uint8)
    tmpl = np.zeros(32, dtype=np.uint8)
    for s0, wd in list(_DATE_FIELDS) + [_FRAC, (_SWITCH, 1)]:
        keep[s0:s0 + wd] = 0xFF
    for p, v in zip(_FIXED_POS[:7], _FIXED_VAL[:7]):
        fix[p] = 0xFF
        tmpl[p] = v
    zero = np.where(keep == 0, 0x30, 0).astype(np.uint8)
    def as64(b):
        return np.frombuffer(b.tobytes(), dtype="<u8")

    return as64(keep), as64(zero), as64(fix), as64(tmpl)


_HEAD_KEEP, _HEAD_ZERO, _HEAD_FIX, _HEAD_TMPL = _head_tables()


def _decode_fixed(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Decode the rows of a (n, L) uint8 array (L >= 234) in the GraspDB layout (values, ticks, switch, ok)."""
    a = np.ascontiguousarray(a)
    n, L = a.shape
    if L < _CONTENT_LEN + 1:
        a = np.concatenate([a, np.full((n, _CONTENT_LEN + 1 - L), 10, dtype=np.uint8)], axis=1)
        n, L = a.shape
    buf = a.tobytes() + b"\0" * 8           # SWAR reads 8 bytes from the last field's sign
    vals = np.empty((n, N_SLOTS))
    ticks, sw, ok = _decode_fixed_block(buf, n, L, vals)
    return vals, ticks, sw, ok


def _parse_graspdb_line(line: bytes) -> tuple[np.ndarray, int, int] | str:
    """General tokenizer for one GraspDB line: (values, ticks, switch) or a reason string."""
    toks = line.split()
    if len(toks) != 7 + N_SLOTS:
        return f"expected {7 + N_SLOTS} space-separated fields (6 date/time, switch, {N_SLOTS} angles), found {len(toks)}"
    try:
        y, mo, d, hh, mi = (int(x) for x in toks[:5])
        sec = float(toks[5])
    except ValueError:
        return f"expected a date and time 'YYYY MM DD hh mm ss.sssss', found {b' '.join(toks[:6]).decode('latin-1')!r}"
    if not (1 <= mo <= 12 and 1 <= d <= 31 and hh < 24 and mi < 60 and 0 <= sec < 61):
        return f"expected a valid date and time, found {b' '.join(toks[:6]).decode('latin-1')!r}"
    try:
        sw = int(float(toks[6]))
    except ValueError:
        return f"expected a numeric switch in field 7, found {toks[6].decode('latin-1')!r}"
    vals = np.empty(N_SLOTS)
    for k, tok in enumerate(toks[7:]):
        try:
            vals[k] = float(tok)
        except ValueError:
            return f"expected a number in field {8 + k} (angle {k + 1}), found {tok.decode('latin-1')!r}"
    days = int(_days_from_civil(np.array([y]), np.array([mo]), np.array([d]))[0])
    ticks = int(round((((days * 24 + hh) * 60 + mi) * 60) * 100000 + sec * 100000))
    return vals, ticks, sw


def _general_graspdb_lines(lines: Sequence[bytes], line_nos: Sequence[int]) -> tuple[list, list, list, list, list[BadRow], list[int]]:
    """Slow path, one line at a time (only lines that break the fixed-width layout).

    Returns kept (values, ticks, switch, line numbers), bad rows and the line
    numbers of blank/comment lines (not data rows)."""
    vals, ticks, sws, lns, bad, skipped = [], [], [], [], [], []
    for ln, no in zip(lines, line_nos):
        s = ln.strip()
        if not s or s.startswith((b"#", b"%")):
            skipped.append(no)
            continue
        r = _parse_graspdb_line(s)
        if isinstance(r, str):
            bad.append(BadRow(no, r, _content(ln)))
        else:
            vals.append(r[0])
            ticks.append(r[1])
            sws.append(r[2])
            lns.append(no)
    return vals, ticks, sws, lns, bad, skipped


def _graspdb_block(buf, line0: int, data0: int, L: int | None, tail: bytes = b"", pool=None,
                   out: np.ndarray | None = None) -> _GraspdbChunk:
    """Parse a block of whole lines (bytes or memoryview, ending in LF) starting at 1-based line ``line0``."""
    arr = np.frombuffer(buf, dtype=np.uint8)
    nb = len(arr)
    fixed = None
    if L is not None and nb % L == 0 and nb:
        # optimistic: the per-line check includes the LF at L - 1, so a clean block needs no
        # separate (serial) pass; only a block with rejects checks that its lines are fixed-width
        n = nb // L
        vals = out[:n] if out is not None and len(out) >= n else np.empty((n, N_SLOTS))
        ticks, sw, ok = _decode_fixed_block(buf, n, L, vals, pool, tail)
        if ok.all():
            return _GraspdbChunk(vals, ticks, sw, np.arange(line0, line0 + n, dtype=np.int64), [], n,
                                 np.arange(data0, data0 + n, dtype=np.int64), n)
        fixed = bool(np.all(arr[L - 1::L] == 10))
    if fixed:
        fast_idx = np.flatnonzero(ok)
        other = np.flatnonzero(~ok)
        other_lines = [bytes(arr[i * L:(i + 1) * L]) for i in other]
        ch = _merge_block(vals[ok], ticks[ok], sw[ok], fast_idx, other, other_lines, line0, data0)
        ch.n_lines = n
        return ch
    data = bytes(buf)
    if b"\r" in data:
        # CR-only / CRLF line ends outside the template: general path on normalised lines
        lines = _split_lines(data)
        ch = _merge_block(np.zeros((0, N_SLOTS)), np.zeros(0, np.int64), np.zeros(0, np.int8), np.zeros(0, np.int64),
                          np.arange(len(lines)), lines, line0, data0)
        ch.n_lines = data.count(b"\n")
        return ch
    # lines of different lengths: the template-length ones still go through the fast decoder
    nl = np.flatnonzero(arr == 10)
    starts = np.concatenate([[0], nl[:-1] + 1])
    lens = nl - starts + 1
    fast = np.flatnonzero(lens == L) if L is not None else np.zeros(0, np.int64)
    if len(fast):
        gathered = arr[starts[fast][:, None] + np.arange(L)].tobytes()
        fv = np.empty((len(fast), N_SLOTS))
        ft, fs, fok = _decode_fixed_block(gathered, len(fast), L, fv, pool, tail)
    else:
        fv, ft, fs, fok = np.zeros((0, N_SLOTS)), np.zeros(0, np.int64), np.zeros(0, np.int8), np.zeros(0, bool)
    is_fast = np.zeros(len(nl), dtype=bool)
    is_fast[fast[fok]] = True
    other = np.flatnonzero(~is_fast)
    other_lines = [data[starts[i]:nl[i] + 1] for i in other]
    ch = _merge_block(fv[fok], ft[fok], fs[fok], fast[fok], other, other_lines, line0, data0)
    ch.n_lines = len(nl)
    return ch


def _bulk_graspdb_lines(lines: Sequence[bytes], line_nos: Sequence[int]):
    """Many non-fixed-width lines (another writer's number format): one C tokenizer call.

    Returns the same tuple as ``_general_graspdb_lines`` or None when any line is
    not a clean 30-number row (then the per-line path finds and reports it)."""
    import pandas as pd

    try:
        df = pd.read_csv(io.BytesIO(b"".join(ln if ln.endswith(b"\n") else ln + b"\n" for ln in lines)), sep=r"\s+",
                         header=None, dtype=np.float64, engine="c", comment=None)
    except (ValueError, pd.errors.ParserError):
        return None
    if df.shape != (len(lines), 7 + N_SLOTS):
        return None
    a = df.to_numpy()
    if not np.isfinite(a[:, :7]).all():
        return None
    head = a[:, :5]
    if np.any(head != np.round(head)):
        return None
    y, mo, d, hh, mi = (head[:, i].astype(np.int64) for i in range(5))
    sec = a[:, 5]
    if not np.all((mo >= 1) & (mo <= 12) & (d >= 1) & (d <= 31) & (hh < 24) & (mi < 60) & (sec >= 0) & (sec < 61)):
        return None
    ticks = (((_days_from_civil(y, mo, d) * 24 + hh) * 60 + mi) * 60) * 100000 + np.rint(sec * 1e5).astype(np.int64)
    vals = np.ascontiguousarray(a[:, 7:])
    return list(vals), list(ticks), list(a[:, 6].astype(np.int8)), list(line_nos), [], []


def _merge_block(fv, ft, fs, fast_idx, other_idx, other_lines, line0: int, data0: int) -> _GraspdbChunk:
    """Combine fast-decoded lines with general-path lines, in line order."""
    nos = [line0 + int(i) for i in other_idx]
    bulk = _bulk_graspdb_lines(other_lines, nos) if len(other_lines) > 256 else None
    gv, gt, gs, gl, bad, skipped = bulk if bulk is not None else _general_graspdb_lines(other_lines, nos)
    lines = np.concatenate([fast_idx.astype(np.int64) + line0, np.asarray(gl, dtype=np.int64)])
    order = np.argsort(lines, kind="stable")
    vals = np.concatenate([fv, np.asarray(gv, dtype=np.float64).reshape(-1, N_SLOTS)])[order]
    ticks = np.concatenate([ft, np.asarray(gt, dtype=np.int64)])[order]
    sw = np.concatenate([fs, np.asarray(gs, dtype=np.int8)])[order]
    lines = lines[order]
    data_lines = np.sort(np.concatenate([lines, np.asarray([b.line for b in bad], dtype=np.int64)]))
    return _GraspdbChunk(vals, ticks, sw, lines, bad, len(data_lines), data0 + np.searchsorted(data_lines, lines))


def _detect_line_length(head: bytes, lines: int = 8) -> tuple[int, bytes] | None:
    """(line length incl. LF, bytes between the last angle and the LF) of the first fixed-width GraspDB line among
    the first ``lines`` (a damaged first line goes through the general tokenizer, the rest stay on the fast path)."""
    start = 0
    for _ in range(lines):
        nl = head.find(b"\n", start)
        if nl < 0:
            return None
        line = head[start:nl]
        start = nl + 1
        content = line.rstrip(b" \r")
        if len(content) != _CONTENT_LEN:
            continue
        a = np.frombuffer(content, dtype=np.uint8)[None, :].copy()
        *_, ok = _decode_fixed(a)
        if ok[0]:
            return len(line) + 1, line[_CONTENT_LEN:]
    return None


def _fill(f, buf: bytearray, filled: int, src: bytearray | None = None, lo: int = 0, hi: int = 0) -> tuple[int, bool]:
    """Copy ``src[lo:hi]`` (the partial last line of the previous block) to the front of ``buf``, then
    read from ``f`` until ``buf`` is full; returns (bytes in buf, end of file reached)."""
    if src is not None:
        buf[:hi - lo] = memoryview(src)[lo:hi]
        filled = hi - lo
    with memoryview(buf) as mv:
        while filled < len(buf):
            k = f.readinto(mv[filled:])
            if not k:
                return filled, True
            filled += k
    return filled, False


def iter_graspdb(path: Path | str, chunk_bytes: int = 1 << 22, threads: int | None = None,
                 reuse: bool = False, into: np.ndarray | None = None, *, start: int = 0, end: int | None = None,
                 line0: int = 1, data0: int = 0) -> Iterator[_GraspdbChunk]:
    """Stream a GraspDB14 file in blocks of whole lines (bounded memory: two blocks at a time).

    The file is read into two reused buffers (no per-block copies): with more than
    one thread, the next block is read in the background while one is decoded.
    ``threads`` (default: CPU count, at most 2) decode sub-blocks in parallel: numpy
    releases the GIL inside its loops.  ``reuse=True`` decodes every block into
    the same values array (no fresh memory per block): a block's ``values`` are
    then only valid until the next block is requested.  ``into`` (rows >= lines
    in the file) receives all values consecutively: blocks decode in place.
    ``start``/``end`` read only that byte range (starting at a line start), whose first line is
    line ``line0`` and first data row ``data0`` of the file.
    """
    from concurrent.futures import ThreadPoolExecutor

    path = Path(path)
    threads = min(2, os.cpu_count() or 1) if threads is None else threads
    pool = ThreadPoolExecutor(threads) if threads > 1 else None
    reader = ThreadPoolExecutor(1) if threads > 1 else None
    pos = 0
    pending = None
    try:
        with open(path, "rb", buffering=0) as raw:
            f = _Bounded(raw, start, end) if start or end is not None else raw
            head = f.read(min(1 << 16, max(chunk_bytes, 4096)))
            det = _detect_line_length(head)
            L, tail = det if det else (None, b"")
            if L is not None:
                chunk_bytes = max(L, (chunk_bytes // L) * L)   # keep fast-path blocks line-aligned
            buf = bytearray(max(chunk_bytes, len(head)))
            nxt = bytearray(len(buf)) if reader is not None else None
            vbuf = np.empty((len(buf) // L + 1, N_SLOTS)) if reuse and L else None
            buf[:len(head)] = head
            filled, eof = _fill(f, buf, len(head))
            try:
                while True:
                    if filled == 0:
                        break
                    if eof:
                        if buf[filled - 1] != 10:   # last line without a line end
                            if filled == len(buf):
                                buf.append(10)
                            else:
                                buf[filled] = 10
                            filled += 1
                        cut = filled
                    else:
                        cut = buf.rfind(b"\n", 0, filled) + 1
                        if cut == 0:  # a line longer than the buffer: grow it
                            if len(buf) > (1 << 28):
                                raise InputError.at(path, line0, "lines ending in LF, CRLF or CR", "no line end in 256 MB")
                            buf.extend(bytes(len(buf)))
                            filled, eof = _fill(f, buf, filled)
                            continue
                    rest = filled - cut
                    if not eof and reader is not None:   # read the next block while this one is decoded
                        if len(nxt) < len(buf):
                            nxt.extend(bytes(len(buf) - len(nxt)))
                        pending = reader.submit(_fill, f, nxt, 0, buf, cut, filled)
                    target = into[pos:] if into is not None else vbuf
                    ch = _graspdb_block(memoryview(buf)[:cut], line0, data0, L, tail, pool, target)
                    ch.n_bytes = cut
                    if into is not None:
                        m = len(ch.values)
                        if not np.shares_memory(ch.values, into):   # general-path block
                            if pos + m > len(into):
                                raise _IntoFull()
                            into[pos:pos + m] = ch.values
                            ch.values = into[pos:pos + m]
                        pos += m
                    line0 += ch.n_lines
                    data0 += ch.n_rows
                    yield ch
                    if pending is not None:
                        filled, eof = pending.result()
                        pending = None
                        buf, nxt = nxt, buf
                    elif eof:
                        filled = 0
                    else:
                        if rest:
                            buf[:rest] = buf[cut:filled]
                        filled, eof = _fill(f, buf, rest)
            finally:
                if pending is not None:   # the file closes after the background read
                    pending.cancel()
                    try:
                        pending.result()
                    except BaseException:
                        pass
    finally:
        if reader is not None:
            reader.shutdown()
        if pool is not None:
            pool.shutdown()


class _IntoFull(Exception):
    """More lines than the preallocated output holds (short lines on the general path)."""


def _read_graspdb_unsized(path: Path, chunk_bytes: int, threads: int | None, rng: dict[str, Any], tick0: int | None) -> RawRecording:
    parts = list(iter_graspdb(path, chunk_bytes, threads, **rng))
    return _graspdb_recording(path, np.concatenate([c.values for c in parts]), np.concatenate([c.ticks for c in parts]),
                              np.concatenate([c.switch for c in parts]), np.concatenate([c.line for c in parts]),
                              np.concatenate([c.data_index for c in parts]), [b for c in parts for b in c.bad],
                              sum(c.n_rows for c in parts), tick0, chunked=bool(rng))


def read_graspdb(path: Path | str, chunk_bytes: int = 1 << 23, threads: int | None = None,
                 progress: Callable[[int], None] | None = None, *, byte_range: tuple[int, int] | None = None,
                 line0: int = 1, data0: int = 0, tick0: int | None = None) -> RawRecording:
    """Read a whole GraspDB14 file (angles in rad; units 'raw' when the name says ``-raw-``).

    ``progress(n_bytes)`` is called after every block.  A chunk of a file: ``byte_range`` (start at a
    line start, end after a line end), whose first line is ``line0`` and first data row ``data0`` of
    the file; ``t`` counts from timestamp ``tick0`` (10 us ticks; default: the chunk's first row) and the
    ticks are kept in ``meta['ticks']``."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as e:
        raise InputError.at(path, None, "a readable file", f"{type(e).__name__}: {e}") from e
    if size == 0:
        raise InputError.at(path, None, "GraspDB14 lines", "an empty file")
    rng: dict[str, Any] = {}
    if byte_range is not None:
        rng = {"start": byte_range[0], "end": byte_range[1], "line0": line0, "data0": data0}
        size = byte_range[1] - byte_range[0]
    # one output array sized from the file: blocks decode straight into it (fresh memory is costly:
    # no per-block arrays, no final concatenate); lines are at least 234 bytes in the fast layout
    cap = size // _CONTENT_LEN + 1
    vals = np.empty((cap, N_SLOTS))
    tk, sws, lns, frs, bad = [], [], [], [], []
    n_rows = pos = n_lines = 0
    try:
        for c in iter_graspdb(path, chunk_bytes, threads, into=vals, **rng):
            tk.append(c.ticks)
            sws.append(c.switch)
            lns.append(c.line)
            frs.append(c.data_index)
            pos += len(c.values)
            bad += c.bad
            n_rows += c.n_rows
            n_lines += c.n_lines
            if progress:
                progress(c.n_bytes)
    except _IntoFull:  # short general-path lines can outnumber the size estimate
        return _read_graspdb_unsized(path, chunk_bytes, threads, rng, tick0)
    ticks, sw, line, frame = (np.concatenate(x) if x else np.zeros(0, np.int64) for x in (tk, sws, lns, frs))
    rec = _graspdb_recording(path, vals[:pos], ticks, sw, line, frame, bad, n_rows, tick0, chunked=bool(rng))
    rec.meta["n_lines"] = n_lines
    return rec


def _tick_of(line: bytes) -> int | None:
    r = _parse_graspdb_line(line.strip()) if line.strip() else "blank"
    return None if isinstance(r, str) else int(r[1])


def graspdb_chunks(path: Path | str, chunk_bytes: int) -> list[dict[str, Any]]:
    """Split a GraspDB14 file into byte ranges of about ``chunk_bytes`` that start at line starts, with
    guesses of what the rows before each range decide (its first line and data row, the file's first
    timestamp, the latest timestamp before it), exact for a clean fixed-width file in time order; a
    chunk's reader reports the true values, so a wrong guess only costs a second read of that chunk."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(1 << 16)
        det = _detect_line_length(head)
        L = det[0] if det else None
        # equal ranges of at most ``chunk_bytes`` (not full ones and a short last one): with the pool's workers
        # taking chunks in turn, a short last chunk leaves a worker idle at the end (on 1 M frames measured neutral,
        # within the noise: 1.558 vs 1.542 s, means of 5 alternating runs)
        n = max(1, -(-size // max(1, chunk_bytes)))
        even = -(-size // n)
        step = max(L, -(-even // L) * L) if L else max(1 << 16, even)
        bounds = [0]
        while bounds[-1] + step < size:
            pos = bounds[-1] + step
            f.seek(pos - 1)
            cut = None
            while cut is None:
                b = f.read(1 << 16)
                if not b:
                    break
                i = b.find(b"\n")
                if i >= 0:
                    cut = f.tell() - len(b) + i + 1
            if cut is None or cut >= size:
                break
            bounds.append(cut)
        bounds.append(size)
        first_nl = head.find(b"\n")
        tick0 = _tick_of(head[:first_nl] if first_nl >= 0 else head)
        out = []
        counted = upto = 0   # lines before byte ``upto``, counted only where the file is not fixed-width
        for k in range(len(bounds) - 1):
            a, b = bounds[k], bounds[k + 1]
            prev = None
            if k:
                f.seek(max(0, a - (L or 4096) - 1))
                tail = f.read(a - f.tell()).rstrip(b"\r\n")
                prev = _tick_of(tail[tail.rfind(b"\n") + 1:])
            if L and a % L == 0:
                line0 = a // L + 1
            else:
                f.seek(upto)
                left = a - upto
                while left > 0:
                    blk = f.read(min(left, 1 << 22))
                    if not blk:
                        break
                    counted += blk.count(b"\n")
                    left -= len(blk)
                upto = a
                line0 = counted + 1
            out.append({"start": a, "end": b, "line0": line0, "data0": line0 - 1, "tick0": tick0, "tick_fk": tick0,
                        "prefmax": prev})
    return out


def _graspdb_recording(path: Path, vals, ticks, sw, line, frame, bad, n_rows, tick0: int | None = None,
                       chunked: bool = False) -> RawRecording:
    if n_rows == 0 and not chunked:
        raise InputError.at(path, None, "GraspDB14 data lines", "none (only blank or comment lines)")
    start = None
    t = None
    if len(ticks) or chunked:
        t0 = int(ticks[0]) if tick0 is None and len(ticks) else tick0
        t = (ticks - (t0 or 0)).astype(np.float64) * 1e-5
        if t0 is not None:
            start = (np.datetime64("1970-01-01T00:00:00", "us") + np.timedelta64(int(t0) * 10, "us")).item().isoformat()
    units = "raw" if re.search(r"(^|[-_])raw([-_.]|$)", path.stem.lower()) else "rad"
    meta = {"start_datetime": start, "switch": sw}
    if chunked:
        meta["ticks"] = ticks
    return RawRecording(str(path), "graspdb", vals, line, frame, t, units, bad, n_rows, meta=meta)


def _encode_fixed_field(values: np.ndarray, int_digits: int, frac_digits: int) -> np.ndarray:
    """(n,) non-negative values -> (n, int_digits + 1 + frac_digits) ASCII digits with a '.'."""
    scale = 10 ** frac_digits
    q = np.rint(np.asarray(values, dtype=np.float64) * scale).astype(np.int64)
    w = int_digits + frac_digits
    out = np.empty((len(q), w + 1), dtype=np.uint8)
    digits = np.empty((len(q), w), dtype=np.int64)
    for i in range(w - 1, -1, -1):
        digits[:, i] = q % 10
        q //= 10
    out[:, :int_digits] = digits[:, :int_digits] + 48
    out[:, int_digits] = 46
    out[:, int_digits + 1:] = digits[:, int_digits:] + 48
    return out


def write_graspdb(path: Path | str, raw_angles_rad: np.ndarray, t: np.ndarray, start_datetime: datetime | str,
                  switch: int | np.ndarray = 1, *, append: bool = False) -> None:
    """Write a GraspDB14 text file: date-time of ``start_datetime + t``, switch, 23 angles (rad).

    Vectorised byte encoding (fast enough to generate benchmark files); every
    angle must be within (-10, 10) rad so lines stay fixed-width like the real files.
    ``append`` adds the lines to an existing file (long files written in pieces).
    """
    v = np.asarray(raw_angles_rad, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if v.ndim != 2 or v.shape[1] != N_SLOTS:
        raise ValueError(f"write_graspdb: expected angles of shape (n, {N_SLOTS}), found {v.shape}")
    if len(t) != len(v):
        raise ValueError(f"write_graspdb: expected {len(v)} timestamps, found {len(t)}")
    if not np.all(np.isfinite(v)) or np.any(np.abs(np.rint(v * 1e5)) >= 1e6):
        raise ValueError("write_graspdb: angles must be finite and within (-10, 10) rad")
    if isinstance(start_datetime, str):
        start_datetime = datetime.fromisoformat(start_datetime)
    n = len(v)
    sw = np.broadcast_to(np.asarray(switch, dtype=np.int64), (n,))
    if np.any((sw < 0) | (sw > 9)):
        raise ValueError("write_graspdb: switch must be a single digit 0-9")
    base = np.datetime64(start_datetime.replace(tzinfo=None), "us")
    t0_ticks = np.int64((base - np.datetime64("1970-01-01T00:00:00", "us")) // np.timedelta64(10, "us"))
    with open(path, "ab" if append else "wb") as f:
        for a in range(0, max(n, 1), 1 << 16):   # bounded memory: 64 k lines at a time
            b = min(n, a + (1 << 16))
            if b > a:
                f.write(_encode_graspdb_lines(v[a:b], t0_ticks + np.rint(t[a:b] * 1e5).astype(np.int64), sw[a:b]))


def _encode_graspdb_lines(v: np.ndarray, ticks: np.ndarray, sw: np.ndarray) -> bytes:
    n = len(v)
    L = _CONTENT_LEN + 2
    out = np.full((n, L), 32, dtype=np.uint8)
    out[:, -1] = 10
    # time: ticks of 1e-5 s since 1970, split into calendar fields
    days, rem = np.divmod(ticks, 86400 * 100000)
    dates = (np.datetime64("1970-01-01", "D") + days.astype("timedelta64[D]"))
    y = dates.astype("datetime64[Y]").astype(np.int64) + 1970
    mo = dates.astype("datetime64[M]").astype(np.int64) % 12 + 1
    d = (dates - dates.astype("datetime64[M]").astype("datetime64[D]")).astype(np.int64) + 1
    hh, rem = np.divmod(rem, 3600 * 100000)
    mi, rem = np.divmod(rem, 60 * 100000)
    for (s0, w), val in zip(_DATE_FIELDS[:5], (y, mo, d, hh, mi)):
        q = val.copy()
        for i in range(w - 1, -1, -1):
            out[:, s0 + i] = q % 10 + 48
            q //= 10
    out[:, 17:25] = _encode_fixed_field(rem / 1e5, 2, 5)
    out[:, _SWITCH] = sw + 48
    # all 23 angle fields at once: (n, 23, 9) bytes " ±d.ddddd", then one block copy into the lines
    q = np.rint(np.abs(v) * 1e5).astype(np.int32)
    fields = np.empty((n, N_SLOTS, _VAL_W), dtype=np.uint8)
    fields[:, :, 0] = 32
    fields[:, :, 1] = np.where(np.signbit(v) & (q > 0), 45, 32)
    fields[:, :, 3] = 46
    for pos in (8, 7, 6, 5, 4):          # 5 decimals, last first (int32 divide chain)
        q2 = q // 10
        fields[:, :, pos] = q - q2 * 10 + 48
        q = q2
    fields[:, :, 2] = q + 48
    out[:, _VAL0:_CONTENT_LEN] = fields.reshape(n, N_SLOTS * _VAL_W)
    return out.tobytes()


# --- annotations (interval sidecar) ----------------------------------------------------


def read_graspdb_annotations(path: Path | str) -> list[tuple[int, int, str]]:
    """``start end label`` lines (1-based inclusive frame indices; ``#`` comments)."""
    path = Path(path)
    try:
        text = path.read_text(errors="replace")
    except OSError as e:
        raise InputError.at(path, None, "a readable annotation file", str(e)) from e
    out = []
    for i, ln in enumerate(text.replace("\r\n", "\n").replace("\r", "\n").split("\n"), start=1):
        s = ln.strip()
        if not s or s.startswith("#"):
            continue
        toks = s.split(None, 2)
        if len(toks) < 3:
            raise InputError.at(path, i, "'start end label'", repr(s))
        try:
            a, b = int(toks[0]), int(toks[1])
        except ValueError as e:
            raise InputError.at(path, i, "integer start and end frames", repr(s)) from e
        if a < 1 or b < a:
            raise InputError.at(path, i, "1 <= start <= end", f"start {a}, end {b}")
        out.append((a, b, toks[2].strip()))
    return out


def write_graspdb_annotations(path: Path | str, intervals: Sequence[tuple[int, int, str]]) -> None:
    """Write ``(start_frame_1based, end_frame_1based, label)`` intervals in the GraspDB14 sidecar format."""
    lines = ["# interval   annotation"]
    for a, b, lab in intervals:
        if int(a) < 1 or int(b) < int(a):
            raise ValueError(f"write_graspdb_annotations: expected 1 <= start <= end, found {a}, {b}")
        if not str(lab).strip() or "\n" in str(lab):
            raise ValueError(f"write_graspdb_annotations: expected a one-line label, found {lab!r}")
        lines.append(f"{int(a):4d} {int(b):4d}    {lab}")
    Path(path).write_text("\n".join(lines) + "\n")
