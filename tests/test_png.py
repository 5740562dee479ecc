"""handpipe's PNG fast path (ISA-L inflate + numpy unfiltering) against OpenCV / libspng and hand-built files."""
from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from handpipe.pipeline.errors import InputError
from handpipe.stages.rgbd import frames as fr
from handpipe.stages.rgbd import png


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)


def _filter_row(row: np.ndarray, prev: np.ndarray, f: int, bpp: int) -> np.ndarray:
    """PNG filter of one row of bytes (the encoder side, written serially as the spec states it)."""
    r, p = row.astype(np.int32), prev.astype(np.int32)
    left = np.r_[np.zeros(bpp, np.int32), r[:-bpp]]
    up_left = np.r_[np.zeros(bpp, np.int32), p[:-bpp]]
    if f == 0:
        pred = np.zeros_like(r)
    elif f == 1:
        pred = left
    elif f == 2:
        pred = p
    elif f == 3:
        pred = (left + p) // 2
    else:
        pa, pb, pc = np.abs(p - up_left), np.abs(left - up_left), np.abs(left + p - 2 * up_left)
        pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, p, up_left))
    return ((r - pred) % 256).astype(np.uint8)


def _encode(img: np.ndarray, filters, *, idat_size: int = 97, ctype: int | None = None) -> bytes:
    """A PNG of ``img`` (uint8 / uint16, 1-4 channels) with the given per-row filters, IDAT split into chunks."""
    h, w = img.shape[:2]
    ch = 1 if img.ndim == 2 else img.shape[2]
    depth = 16 if img.dtype == np.uint16 else 8
    ctype = {1: 0, 2: 4, 3: 2, 4: 6}[ch] if ctype is None else ctype
    data = img.astype(">u2").view(np.uint8) if depth == 16 else img
    rows = np.ascontiguousarray(data).reshape(h, -1)
    bpp = ch * depth // 8
    raw, prev = bytearray(), np.zeros(rows.shape[1], np.uint8)
    for y in range(h):
        raw.append(filters[y])
        raw += _filter_row(rows[y], prev, filters[y], bpp).tobytes()
        prev = rows[y]
    z = zlib.compress(bytes(raw), 6)
    out = png.SIGNATURE + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, ctype, 0, 0, 0))
    for a in range(0, len(z), idat_size):
        out += _chunk(b"IDAT", z[a:a + idat_size])
    return out + _chunk(b"IEND", b"")


@pytest.mark.parametrize("shape,dtype", [((23, 17, 3), np.uint8), ((9, 31, 4), np.uint8), ((14, 11), np.uint8),
                                         ((13, 29), np.uint16), ((7, 5, 3), np.uint16)])
def test_opencv_written_pngs_decode_exactly(tmp_path, shape, dtype):
    rng = np.random.default_rng(sum(shape))
    img = rng.integers(0, np.iinfo(dtype).max, shape, dtype=dtype, endpoint=True)
    p = tmp_path / "x.png"
    cv2.imwrite(str(p), img)
    ref = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    got = png.decode(p.read_bytes())
    if got.ndim == 3 and got.shape[2] >= 3:  # PNG order is RGB(A); OpenCV's is BGR(A)
        got = np.concatenate([got[:, :, 2::-1], got[:, :, 3:]], axis=2)
    assert got.dtype == ref.dtype and np.array_equal(got, ref)


def test_none_sub_up_rows_in_any_mix_decode_exactly():
    rng = np.random.default_rng(7)
    for img in (rng.integers(0, 256, (40, 19, 3), dtype=np.uint8), rng.integers(0, 65536, (33, 21), dtype=np.uint16)):
        for filters in ([1] * len(img), [2] * len(img), [0] * len(img), list(rng.integers(0, 3, len(img)))):
            got = png.decode(_encode(img, filters))
            assert got is not None and got.dtype == img.dtype and np.array_equal(got, img), filters


def test_average_paeth_interlaced_and_palette_fall_back_to_libspng_or_opencv(tmp_path):
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (16, 12, 3), dtype=np.uint8)
    for f in (3, 4):
        data = _encode(img, [1] * 8 + [f] + [1] * 7)
        assert png.decode(data) is None
        p = tmp_path / f"f{f}.png"
        p.write_bytes(data)
        rgb, _ = fr.read_pair(p, _depth(tmp_path, img.shape), channel_order="rgb")
        assert np.array_equal(rgb, img)  # the encoder above is right: libspng agrees
    assert png.decode(_encode(img[:, :, 0], [1] * 16, ctype=3)) is None  # palette
    assert png.decode(b"GIF89a" + bytes(40)) is None


def _depth(tmp_path, shape):
    p = tmp_path / "d.png"
    cv2.imwrite(str(p), np.full(shape[:2], 700, np.uint16))
    return p


def test_extra_image_data_is_ignored_as_libpng_does():
    img = np.random.default_rng(4).integers(0, 256, (6, 5, 3), dtype=np.uint8)
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(6)) + bytes(40)  # 40 bytes too many
    data = png.SIGNATURE + _chunk(b"IHDR", struct.pack(">IIBBBBB", 5, 6, 8, 2, 0, 0, 0))
    data += _chunk(b"IDAT", zlib.compress(raw)) + _chunk(b"IEND", b"")
    assert np.array_equal(png.decode(data), img)
    short = png.SIGNATURE + _chunk(b"IHDR", struct.pack(">IIBBBBB", 5, 6, 8, 2, 0, 0, 0))
    short += _chunk(b"IDAT", zlib.compress(raw[:50])) + _chunk(b"IEND", b"")
    with pytest.raises(png.PNGError, match="expected 96"):
        png.decode(short)


def test_truncated_and_corrupt_files_are_refused_with_the_file_named(tmp_path):
    img = np.random.default_rng(1).integers(0, 256, (20, 20, 3), dtype=np.uint8)
    good = _encode(img, [1] * 20, idat_size=300)
    d = _depth(tmp_path, img.shape)
    assert np.array_equal(png.decode(good[:-12]), img)  # no IEND, but every pixel is there
    for name, data in (("cut.png", good[: len(good) // 2]), ("cut_at_chunk.png", good[:8 + 25 + 12 + 300]),
                       ("flip.png", good[:60] + bytes([good[60] ^ 0xFF]) + good[61:])):
        with pytest.raises(png.PNGError):
            png.decode(data)
        (tmp_path / name).write_bytes(data)
        for order in ("rgb", "bgr"):
            with pytest.raises(InputError, match=f"{name}: expected a colour image, found an unreadable image .damaged PNG"):
                fr.read_pair(tmp_path / name, d, channel_order=order)
        with pytest.raises(InputError, match=f"{name}: expected a 16-bit depth PNG, found an unreadable image"):
            fr.read_pair(tmp_path / "c.png" if (tmp_path / "c.png").exists() else _color(tmp_path, img), tmp_path / name)
    # a damaged file the fast path does not handle (Paeth rows) must not reach libspng, which would
    # decode it without complaint: the CRCs are checked first
    paeth = _encode(img, [4] * 20, idat_size=300)
    assert png.decode(paeth) is None
    png.verify(paeth)
    k = 8 + 25 + 8 + 300  # the first IDAT chunk's CRC: its data still inflates
    (tmp_path / "paeth_bad.png").write_bytes(paeth[:k] + bytes([paeth[k] ^ 0x55]) + paeth[k + 1:])
    with pytest.raises(InputError, match="paeth_bad.png: .*CRC mismatch in the 'IDAT' chunk"):
        fr.read_pair(tmp_path / "paeth_bad.png", d, channel_order="rgb")


def _color(tmp_path, img):
    p = tmp_path / "c.png"
    cv2.imwrite(str(p), img)
    return p


def test_depth_pngs_go_through_the_fast_path_with_the_same_checks(tmp_path):
    c = tmp_path / "c.png"
    cv2.imwrite(str(c), np.zeros((6, 8, 3), np.uint8))
    d16 = tmp_path / "d16.png"
    d16.write_bytes(_encode(np.arange(48, dtype=np.uint16).reshape(6, 8) * 1000, [2] * 6))
    _, d = fr.read_pair(c, d16)
    assert d.dtype == np.uint16 and d[5, 7] == 47000
    d8 = tmp_path / "d8.png"
    d8.write_bytes(_encode(np.zeros((6, 8), np.uint8), [0] * 6))
    with pytest.raises(InputError, match="8-bit depth"):
        fr.read_pair(c, d8)


def test_rgba_colour_comes_back_as_contiguous_rgb_or_bgr(tmp_path):
    img = np.random.default_rng(5).integers(0, 256, (12, 16, 4), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "c.png"), img)  # OpenCV writes BGRA
    d = _depth(tmp_path, img.shape)
    bgr, _ = fr.read_pair(tmp_path / "c.png", d)
    rgb, _ = fr.read_pair(tmp_path / "c.png", d, channel_order="rgb")
    assert np.array_equal(bgr, img[:, :, :3]) and np.array_equal(rgb, img[:, :, 2::-1])
    assert bgr.flags["C_CONTIGUOUS"] and rgb.flags["C_CONTIGUOUS"]

