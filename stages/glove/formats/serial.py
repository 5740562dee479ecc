"""Raw CyberGlove serial capture: records ``echo byte ('G' or 'S'), one uint8 per sensor, NUL``,
concatenated.  Reader (streaming, re-synchronising on damaged records), detection, chunking and writer."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from handpipe.schemas.errors import InputError

from .records import _CONTENT_CHARS, BadRow, RawRecording, _Bounded

_ECHO = (ord("G"), ord("S"))


def write_serial_capture(path: Path | str, raw_uint8: np.ndarray, echo: bytes = b"G") -> None:
    """Concatenated CyberGlove records: echo byte, one uint8 per sensor, NUL."""
    raw = np.asarray(raw_uint8)
    if raw.ndim != 2 or raw.dtype != np.uint8:
        raise ValueError(f"write_serial_capture: expected a (n, n_sensors) uint8 array, found {raw.shape} {raw.dtype}")
    n, k = raw.shape
    rec = np.empty((n, k + 2), dtype=np.uint8)
    rec[:, 0] = echo[0]
    rec[:, 1:-1] = raw
    rec[:, -1] = 0
    with open(path, "wb") as f:
        f.write(rec.tobytes())


def _serial_record_len(head: np.ndarray, candidates: Sequence[int]) -> int | None:
    for k in candidates:
        r = k + 2
        if len(head) >= r and head[0] in _ECHO and head[r - 1] == 0:
            m = min(len(head) // r, 64)
            a = head[: m * r].reshape(m, r)
            good = np.isin(a[:, 0], _ECHO) & (a[:, -1] == 0)
            # the first records of a capture must frame cleanly (later damage is quarantined)
            if good[: min(m, 4)].all():
                return r
    return None


def detect_serial(path: Path | str, candidates: Sequence[int] = (22, 18, 23)) -> int | None:
    """Number of sensors per record if ``path`` looks like a raw serial capture, else None."""
    with open(path, "rb") as f:
        head = np.frombuffer(f.read(4096), dtype=np.uint8)
    r = _serial_record_len(head, candidates)
    return None if r is None else r - 2


def _truncated_tail(rec_no: int, R: int, n_sensors: int, carry: bytes):
    """The chunk ``iter_serial`` yields for the incomplete record that ends a capture (quarantined)."""
    return (np.zeros((0, n_sensors), np.uint8), np.zeros(0, np.int64),
            [BadRow(rec_no, f"expected a complete {R}-byte record, found a truncated record of {len(carry)} bytes at the end of the file",
                    carry.hex()[:_CONTENT_CHARS])], 1)


def iter_serial(path: Path | str, n_sensors: int, chunk_records: int = 1 << 16, *, records: tuple[int, int] | None = None
                ) -> Iterator[tuple[np.ndarray, np.ndarray, list[BadRow], int]]:
    """Stream records: yields (raw (m, n_sensors) uint8, record numbers (1-based), bad, records seen).
    ``records=(a, b)``: only the 0-based records a..b-1 of a capture whose records are all whole (a chunk)."""
    R = n_sensors + 2
    rec_no = 1 if records is None else records[0] + 1
    carry = b""
    base = 0 if records is None else records[0] * R   # file offset of buf[0]
    with open(path, "rb", buffering=0) as raw_f:
        f = raw_f if records is None else _Bounded(raw_f, records[0] * R, records[1] * R)
        while True:
            more = f.read(chunk_records * R)
            buf = carry + more
            if not buf:
                break
            eof = not more
            arr = np.frombuffer(buf, dtype=np.uint8)
            m = len(arr) // R
            a = arr[: m * R].reshape(m, R)
            good = np.isin(a[:, 0], _ECHO) & (a[:, -1] == 0)
            if good.all():
                out, pos = a[:, 1:-1], m * R
                yield out, np.arange(rec_no, rec_no + m, dtype=np.int64), [], m
                rec_no += m
                carry = buf[pos:]
                base += pos
                if eof:
                    if carry:
                        yield _truncated_tail(rec_no, R, n_sensors, carry)
                    break
                continue
            # resynchronise around broken records (rare: a loop over breaks, not over frames)
            pieces, nums, bad = [], [], []
            p, seen = 0, 0
            limit = len(arr) if eof else max(0, len(arr) - R)  # keep a tail for the next read
            while p + R <= len(arr) and (p < limit or eof):
                # take the longest aligned run of good records from p
                mm = (len(arr) - p) // R
                aa = arr[p: p + mm * R].reshape(mm, R)
                gg = np.isin(aa[:, 0], _ECHO) & (aa[:, -1] == 0)
                run = mm if gg.all() else int(np.argmin(gg))
                if run:
                    pieces.append(aa[:run, 1:-1])
                    nums.append(np.arange(rec_no, rec_no + run, dtype=np.int64))
                    rec_no += run
                    seen += run
                    p += run * R
                    continue
                # broken record at p: find the next start q > p where a record (and the following one) is valid
                cand = np.flatnonzero(np.isin(arr[p + 1:], _ECHO)) + p + 1
                cand = cand[cand + R - 1 < len(arr)]
                valid = cand[arr[cand + R - 1] == 0]
                nxt = None
                for q in valid[:1000]:
                    if q + 2 * R - 1 >= len(arr) or (arr[q + R] in _ECHO and arr[q + 2 * R - 1] == 0):
                        nxt = int(q)
                        break
                q = nxt if nxt is not None else len(arr)
                if nxt is None and not eof:
                    break
                # the glove sends one record per clock tick (frame = record index): junk that spans
                # several record lengths stands for several lost records; round() so that a record
                # that lost or gained a few bytes still counts once (at least one per junk run)
                junk = bytes(arr[p:q])
                k = max(1, int(math.floor(len(junk) / R + 0.5)))
                for i in range(k):
                    piece = junk[i * R:(i + 1) * R] if i < k - 1 else junk[i * R:]
                    bad.append(BadRow(rec_no, f"expected a {R}-byte record '{chr(_ECHO[0])}' + {n_sensors} sensor bytes + NUL at byte offset "
                                              f"{base + p + i * R}, found {len(piece)} bytes that are not one (truncated or corrupt record"
                                              f"{f', {i + 1} of {k} in a {len(junk)}-byte run' if k > 1 else ''})", piece.hex()[:_CONTENT_CHARS]))
                    rec_no += 1
                    seen += 1
                p = q
            carry = bytes(arr[p:])
            base += p
            out = np.concatenate(pieces) if pieces else np.zeros((0, n_sensors), np.uint8)
            yield out, (np.concatenate(nums) if nums else np.zeros(0, np.int64)), bad, seen
            if eof:
                if carry:
                    yield _truncated_tail(rec_no, R, n_sensors, carry)
                break


def read_serial_capture(path: Path | str, n_sensors: int | None = None, *, rate: float | None = None,
                        progress: Callable[[int], None] | None = None, records: tuple[int, int] | None = None) -> RawRecording:
    path = Path(path)
    size = path.stat().st_size
    if size == 0:
        raise InputError.at(path, None, "serial records", "an empty file")
    if n_sensors is None:
        n_sensors = detect_serial(path)
        if n_sensors is None:
            with open(path, "rb") as f:
                head = f.read(8)
            raise InputError.at(path, 1, "CyberGlove serial records ('G'/'S', 18 or 22 sensor bytes, NUL)", f"bytes {head.hex()}",
                                "give a `layout` for another sensor count", param="layout")
    cap = size // (n_sensors + 2) + 1
    raw = np.empty((cap, n_sensors), dtype=np.uint8)
    nums = np.empty(cap, dtype=np.int64)
    bad: list[BadRow] = []
    n_rows = pos = 0
    if records is not None:
        cap = records[1] - records[0]
        raw = np.empty((cap, n_sensors), dtype=np.uint8)
        nums = np.empty(cap, dtype=np.int64)
    for vals, rn, b, seen in iter_serial(path, n_sensors, records=records):
        m = len(vals)
        raw[pos:pos + m] = vals
        nums[pos:pos + m] = rn
        pos += m
        bad += b
        n_rows += seen
        if progress:
            progress(seen * (n_sensors + 2))
    raw, nums = raw[:pos], nums[:pos]
    return RawRecording(str(path), "serial", raw, nums, nums - 1, None, "raw", bad, n_rows, meta={"rate_hz": rate, "n_sensors": n_sensors})


def serial_chunks(path: Path | str, n_sensors: int | None, chunk_bytes: int) -> tuple[int, list[tuple[int, int]]] | None:
    """(sensors, [(first, end) record ranges of about ``chunk_bytes``]) of a serial capture whose size is a
    whole number of records, or None (too small, or not a serial capture).  Valid only if every record is
    whole; a chunk that meets a broken one says so (``bad``) and the capture is then read in one piece,
    since re-synchronising runs across chunk ends."""
    path = Path(path)
    if n_sensors is None:
        n_sensors = detect_serial(path)
    if n_sensors is None:
        return None
    R = n_sensors + 2
    size = path.stat().st_size
    if size % R or size <= chunk_bytes:
        return None
    n = size // R
    k = max(1, -(-size // max(1, chunk_bytes)))   # equal ranges of at most chunk_bytes (as graspdb_chunks)
    step = max(1, -(-n // k))
    return n_sensors, [(a, min(n, a + step)) for a in range(0, n, step)]
