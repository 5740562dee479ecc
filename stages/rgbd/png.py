"""PNG decoding for RGB-D frames: ISA-L inflate + vectorised unfiltering.

Why a decoder of our own: ingest is decode-bound, and ~90 % of a noisy colour PNG's decode time is
inflate.  ISA-L (python-isal) inflates ~2.8× faster than zlib, which libpng (OpenCV) and libspng
use.  After inflate each row carries a filter byte; rows filtered None, Sub or Up unfilter as
numpy cumulative sums (Sub: along the row, per byte mod 256, ``bpp`` bytes apart; Up: down a run of
rows), which is what OpenCV's encoder writes (Sub on every row — the simulator, DexYCB and most
RGB-D tools save frames with OpenCV).  Average and Paeth rows need a serial pass per pixel; those
images, and interlaced, palette or sub-byte ones, return None and the caller falls back to
libspng / OpenCV.

Integrity: a damaged file (truncated, a critical chunk whose CRC does not match, or data that fails
the zlib stream's Adler-32, which inflate checks) raises ``PNGError``.  The size declared in the header
is checked against ``max_pixels`` (and the caller's expected size) before anything is inflated, so a
small file declaring a huge image costs nothing.  libspng as pyspng builds it decodes corrupt data
without complaint, so ``verify`` checks every chunk's CRC before a file goes to it.
"""
from __future__ import annotations

import struct

import numpy as np

try:  # ISA-L's inflate; zlib (same results, ~2.8x slower) when python-isal is missing
    from isal.isal_zlib import crc32 as _crc32
    from isal.isal_zlib import decompress as _inflate
    INFLATE = "isal"
except ImportError:  # pragma: no cover - depends on the environment
    from zlib import crc32 as _crc32
    from zlib import decompress as _inflate
    INFLATE = "zlib"

SIGNATURE = b"\x89PNG\r\n\x1a\n"
_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}  # colour type → samples per pixel (3: palette, not handled)
_unpack_chunk = struct.Struct(">I4s").unpack_from
_unpack_ihdr = struct.Struct(">IIBBBBB").unpack_from
_unpack_u32 = struct.Struct(">I").unpack_from


# default limit on width x height (a 100-megapixel frame is ~10x the largest RGB-D camera's)
MAX_PIXELS = 100_000_000


class PNGError(ValueError):
    """A damaged PNG file: truncated, or its data fails a checksum."""


def header(data: bytes) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from the IHDR chunk, which must come first and pass its CRC."""
    if data[:8] != SIGNATURE:
        raise PNGError("not a PNG (no PNG signature)")
    if len(data) < 33:
        raise PNGError(f"truncated: {len(data)} bytes, shorter than a PNG header")
    length, kind = _unpack_chunk(data, 8)
    if kind != b"IHDR" or length != 13:
        raise PNGError(f"expected the 13-byte IHDR chunk first, found {kind!r} of {length} bytes")
    if _crc32(data[12:29]) & 0xFFFFFFFF != _unpack_u32(data, 29)[0]:
        raise PNGError("CRC mismatch in the 'IHDR' chunk at byte 8: the file is corrupt")
    w, h, depth, ctype = _unpack_ihdr(data, 16)[:4]
    if not w or not h or w > 2**31 - 1 or h > 2**31 - 1:
        raise PNGError(f"expected a width and height of 1 to 2^31-1 pixels, found {w}x{h}")
    return w, h, depth, ctype


def check_size(data: bytes, max_pixels: int | None = None, expect: tuple[int, int] | None = None) -> tuple[int, int]:
    """The declared (width, height), refused before any inflate when over ``max_pixels`` or not ``expect``."""
    w, h, _, _ = header(data)
    limit = MAX_PIXELS if max_pixels is None else max_pixels
    if w * h > limit:
        raise PNGError(f"declares {w}x{h} = {w * h} pixels, more than the limit of {limit} (--max-pixels)")
    if expect is not None and (w, h) != tuple(expect):
        raise PNGError(f"declares {w}x{h} pixels, expected {expect[0]}x{expect[1]} as the camera intrinsics say")
    return w, h


def decode(data: bytes, max_pixels: int | None = None, expect: tuple[int, int] | None = None) -> np.ndarray | None:
    """Pixels of a PNG as stored: (h, w) or (h, w, c) uint8 / uint16 (native byte order), channels
    in PNG order (RGB[A]); None when the file is not a PNG this fast path handles (see module doc);
    PNGError when it is a damaged one, or declares more than ``max_pixels`` / not the ``expect``-ed size."""
    if data[:8] != SIGNATURE:
        return None
    check_size(data, max_pixels, expect)
    mv = memoryview(data)
    pos, n_data = 8, len(data)
    ihdr = None
    idat: list[memoryview] = []
    while pos + 8 <= n_data:
        length, kind = _unpack_chunk(data, pos)
        body = pos + 8
        if body + length + 4 > n_data:
            raise PNGError(f"truncated: the {kind.decode('latin-1')!r} chunk at byte {pos} runs past the end of the file")
        if kind == b"IHDR":
            ihdr = _unpack_ihdr(data, body)
        elif kind == b"IDAT":
            if _crc32(mv[pos + 4:body + length]) & 0xFFFFFFFF != _unpack_u32(data, body + length)[0]:
                raise PNGError(f"CRC mismatch in the 'IDAT' chunk at byte {pos}: the file is corrupt")
            idat.append(mv[body:body + length])
        elif kind == b"IEND":
            break
        pos = body + length + 4
    # a file cut at a chunk boundary has no IEND: accepted only if the image data is complete (below)
    if ihdr is None or not idat:
        raise PNGError("no IHDR or no IDAT chunk: not a complete PNG")
    w, h, depth, ctype, comp, filt, interlace = ihdr
    ch = _CHANNELS.get(ctype)
    if ch is None or depth not in (8, 16) or comp or filt or interlace or not w or not h:
        return None
    bpp = ch * depth // 8
    stride = w * bpp + 1
    try:
        raw = _inflate(idat[0] if len(idat) == 1 else b"".join(idat), bufsize=stride * h)
    except Exception as e:  # isal.IsalError / zlib.error: a cut or corrupt stream
        raise PNGError(f"image data does not inflate ({e})") from None
    if len(raw) < stride * h:
        raise PNGError(f"image data holds {len(raw)} bytes, expected {stride * h} for {w}x{h}")
    # bytes beyond the image are ignored, as libpng does ("extra compressed data" is only a warning)
    rows = np.frombuffer(raw, np.uint8, count=stride * h).reshape(h, stride)
    filters = rows[:, 0]
    px = rows[:, 1:].reshape(h, w, bpp)
    if (filters == 1).all():  # OpenCV's choice: one vectorised pass
        out = np.cumsum(px, axis=1, dtype=np.uint8)
    else:
        if filters.max() > 2:
            return None  # Average / Paeth rows
        out = np.empty((h, w, bpp), np.uint8)
        cuts = np.flatnonzero(np.diff(filters)) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, h]):
            f = filters[a]
            if f == 0:
                out[a:b] = px[a:b]
            elif f == 1:
                np.cumsum(px[a:b], axis=1, dtype=np.uint8, out=out[a:b])
            else:  # Up: each row adds the reconstructed row above (zero above the first)
                np.cumsum(px[a:b], axis=0, dtype=np.uint8, out=out[a:b])
                if a:
                    out[a:b] += out[a - 1]
    if depth == 16:
        out = out.view(">u2").astype(np.uint16)
    return out[:, :, 0] if ch == 1 else out


def verify(data: bytes) -> None:
    """Check the CRC of every critical chunk (and that no chunk is cut): PNGError on the first bad
    one.  Ancillary chunks (lower-case first letter) are skipped, as libpng only warns on them."""
    pos, n_data = 8, len(data)
    mv = memoryview(data)
    while pos + 8 <= n_data:
        length, kind = _unpack_chunk(data, pos)
        end = pos + 8 + length
        if end + 4 > n_data:
            raise PNGError(f"truncated: the {kind.decode('latin-1')!r} chunk at byte {pos} runs past the end of the file")
        if kind[0] < 97 and _crc32(mv[pos + 4:end]) & 0xFFFFFFFF != _unpack_u32(data, end)[0]:
            raise PNGError(f"CRC mismatch in the {kind.decode('latin-1')!r} chunk at byte {pos}: the file is corrupt")
        if kind == b"IEND":
            return
        pos = end + 4
