"""Images as the vision code wants them: one rule for turning any frame into 8-bit grey.

Every detector (chessboard corners, laser spot, camera calibration, engraved dots) reads its
input through :func:`gray8`, so an image means the same thing to all of them: a 16-bit frame is
scaled by 1/257 (65535 -> 255, the photometry kept), never stretched to its own range, which
would make the same scene look different from frame to frame.

:func:`read_image` decodes the greyscale PNGs of a session itself (ISA-L's inflate and a compiled
unfilter); every other file goes to ``cv2.imdecode``. :func:`encode_png` writes the x-y scan's
PNGs so that they decode fast: every row with PNG's Up filter (the one filter whose undoing
vectorises; libpng's adaptive choice picks Average and Paeth rows, which must be undone pixel
after pixel) and Huffman-only deflate (sensor noise leaves deflate's matching nothing to find).
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
from isal import isal_zlib
from numba import njit

__all__ = ["decode_grey_png", "encode_png", "gray8", "read_image"]


def gray8(image, name: str = "image", *, error: Callable[[str], Exception] = ValueError,
          integer_only: bool = False) -> np.ndarray:
    """A single-channel uint8 image.

    Parameters
    ----------
    image : (H, W), (H, W, 3) or (H, W, 4) ndarray
        uint8 is used as is; uint16 is scaled by 1/257; bool becomes 0/255; other numbers are
        taken as grey levels in [0, 255] (rounded and clipped). Three or four channels are BGR(A)
        (OpenCV's order) and are converted with OpenCV's luminance weights (uint8) or averaged.
    name : str
        What the image is, for the messages (e.g. ``"led_image"``, ``"the scan"``).
    error : callable
        Builds the exception raised for an unusable image from its message (default ValueError).
    integer_only : bool
        Refuse anything but 8- and 16-bit images (scans, whose format is fixed).

    Returns
    -------
    (H, W) ndarray of uint8

    Examples
    --------
    >>> gray8(np.full((2, 2), 65535, dtype=np.uint16))
    array([[255, 255],
           [255, 255]], dtype=uint8)
    """
    if not isinstance(image, np.ndarray) or image.size == 0:
        raise error(f"{name} is not an image (got {type(image).__name__}); pass it as a numpy array")
    img = image
    if img.ndim == 3 and img.shape[2] in (3, 4):
        if img.dtype == np.uint8 or img.dtype == np.uint16:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        elif not integer_only:
            img = np.asarray(img, dtype=np.float64).mean(axis=2)
    if img.ndim != 2:
        raise error(f"{name} has shape {image.shape}; expected a (H, W) grey or (H, W, 3) colour image")
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        return (img // 257).astype(np.uint8)
    if integer_only:
        raise error(f"{name} must be an 8- or 16-bit image, got dtype {img.dtype}")
    if img.dtype == bool:
        return img.astype(np.uint8) * 255
    if np.issubdtype(img.dtype, np.number):
        f = np.asarray(img, dtype=np.float64)
        if not np.isfinite(f).all():
            raise error(f"{name} holds {int((~np.isfinite(f)).sum())} non-finite pixels; re-capture the frame")
        return np.clip(np.rint(f), 0, 255).astype(np.uint8)
    raise error(f"{name} has dtype {img.dtype}; expected a numeric image (uint8 or uint16)")


def read_image(path) -> np.ndarray | None:
    """An image file decoded as stored (bit depth and channels kept), or None if unreadable.

    None covers a missing file, an empty one and bytes that do not decode, so that batch
    processing flags the point instead of stopping. Greyscale PNGs go to
    :func:`decode_grey_png`, everything else to ``cv2.imdecode`` (from the bytes rather than
    ``cv2.imread``, which cannot open non-ASCII paths on Windows).
    """
    p = Path(path)
    if not p.is_file():
        return None
    data = p.read_bytes()
    if not data:
        return None
    img = decode_grey_png(data)
    return img if img is not None else cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(kind: bytes, payload) -> list:
    """One PNG chunk as a list of byte strings (length, type, payload, CRC of type + payload)."""
    crc = zlib.crc32(payload, zlib.crc32(kind)) & 0xFFFFFFFF
    return [struct.pack(">I", len(payload)), kind, payload, struct.pack(">I", crc)]


def encode_png(image, *, compression: int = 1, mostly_flat: bool = False) -> bytes:
    """An image as PNG bytes, written for fast decoding by :func:`decode_grey_png`.

    A 2-D uint8 or uint16 image is written here: every row with PNG's Up filter (the
    difference to the row above; undoing it is a vectorised add, where the Average and Paeth
    rows that libpng's adaptive choice prefers must be undone pixel by pixel, the larger part
    of the decoding time) and deflated by zlib. The file is a plain PNG that every reader
    decodes. Other images (colour, other types) go to ``cv2.imencode`` with the same options.

    Measured on the simulated camera's 700 x 875 x-y scan images (2026-12-21, shared 2-core
    machine, load 5): 276 KB for a laser image and 289 KB for an LED image, against 262 and
    278 KB from ``cv2.imencode`` (Huffman-only); :func:`read_image` reads one back in 1.7 ms
    CPU (median), the same image written by OpenCV in 2.8 ms; encoding takes 10 ms, OpenCV's 19.

    Parameters
    ----------
    image : (H, W) ndarray of uint8 or uint16, or any image ``cv2.imencode`` writes
        The pixels [DN]; 16-bit samples are stored big-endian, as PNG requires.
    compression : int
        0 stores the rows uncompressed; 1 to 9 deflate them (``zlib`` level; with the
        strategies below the level changes little).
    mostly_flat : bool
        The image is mostly one grey level (a cropped x-y image): deflate's run-length
        strategy, which stores the flat part in a few bytes, instead of Huffman-only coding,
        which suits sensor noise (matching finds nothing in it and costs time).

    Returns
    -------
    bytes
        The PNG file.

    Raises
    ------
    ValueError
        ``compression`` is not 0 to 9, or OpenCV cannot write the image (e.g. two channels).

    Examples
    --------
    >>> img = (np.arange(12, dtype=np.uint8) * 20).reshape(3, 4)
    >>> np.array_equal(cv2.imdecode(np.frombuffer(encode_png(img), np.uint8), cv2.IMREAD_UNCHANGED), img)
    True
    """
    level = int(compression)
    if isinstance(compression, bool) or not 0 <= level <= 9 or level != compression:
        raise ValueError(f"compression must be a PNG compression level 0 to 9, got {compression!r}")
    img = np.asarray(image)
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16) or img.size == 0:
        strategy = cv2.IMWRITE_PNG_STRATEGY_RLE if mostly_flat else cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY
        try:
            ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, level,
                                                 cv2.IMWRITE_PNG_STRATEGY, strategy])
        except cv2.error:
            ok = False
        if not ok:
            raise ValueError(f"OpenCV cannot write an image of shape {img.shape} and dtype {img.dtype} as PNG; "
                             "pass a grey (H, W) or colour (H, W, 3) image of uint8 or uint16")
        return buf.tobytes()
    h, w = img.shape
    depth = 8 * img.dtype.itemsize
    rows = img.astype(">u2").view(np.uint8) if depth == 16 else img
    raw = np.empty((h, rows.shape[1] + 1), dtype=np.uint8)
    raw[:, 0] = 2
    raw[0, 1:] = rows[0]
    # uint8 arithmetic wraps modulo 256, which is PNG's filter arithmetic.
    np.subtract(rows[1:], rows[:-1], out=raw[1:, 1:])
    strategy = zlib.Z_RLE if mostly_flat else zlib.Z_HUFFMAN_ONLY
    z = zlib.compressobj(level, zlib.DEFLATED, 15, 9, strategy if level else zlib.Z_DEFAULT_STRATEGY)
    data = z.compress(raw) + z.flush()
    ihdr = struct.pack(">IIBBBBB", w, h, depth, 0, 0, 0, 0)
    return b"".join([_PNG_SIGNATURE, *_chunk(b"IHDR", ihdr), *_chunk(b"IDAT", data), *_chunk(b"IEND", b"")])


def decode_grey_png(data) -> np.ndarray | None:
    """A non-interlaced 8- or 16-bit greyscale PNG decoded, or None for anything else.

    The x-y scan stores its images as such PNGs, two per grid point, and decoding them
    with OpenCV (libpng) cost as much as measuring the point. Here the chunks are read
    in Python, the image data inflated by ISA-L (``isal``, the zlib format with its
    Adler-32 check) without joining the chunks first, and the rows unfiltered by compiled
    code (every filter type; Up rows, which :func:`encode_png` writes, vectorise). None
    (for ``cv2.imdecode`` to decide, and to refuse what is damaged) for other formats, a
    colour or palette image, interlacing, a header whose CRC does not match, or data that
    does not inflate to the image's size.

    Parameters
    ----------
    data : bytes-like or (N,) ndarray of uint8
        The file's bytes.

    Returns
    -------
    (H, W) ndarray of uint8 or uint16, or None
        The pixels as stored (16-bit samples in native byte order).

    Examples
    --------
    >>> img = (np.arange(12, dtype=np.uint8) * 20).reshape(3, 4)
    >>> ok, buf = cv2.imencode(".png", img)
    >>> np.array_equal(decode_grey_png(buf), img)
    True
    """
    if isinstance(data, np.ndarray):
        data = np.ascontiguousarray(data, dtype=np.uint8).reshape(-1)
    buf = memoryview(data).cast("B")
    size = len(buf)
    if size < 33 or buf[:8] != _PNG_SIGNATURE or buf[12:16] != b"IHDR":
        return None
    w, h, depth, colour, comp, filt, interlace = struct.unpack_from(">IIBBBBB", buf, 16)
    if (zlib.crc32(buf[12:29]) & 0xFFFFFFFF) != struct.unpack_from(">I", buf, 29)[0]:
        return None
    if colour != 0 or depth not in (8, 16) or comp or filt or interlace or w == 0 or h == 0:
        return None
    bpp = depth // 8
    stride = w * bpp
    expected = h * (stride + 1)
    parts = []
    pos = 33
    while pos + 12 <= size:
        n = struct.unpack_from(">I", buf, pos)[0]
        kind = buf[pos + 4:pos + 8]
        if pos + 12 + n > size:
            return None
        if kind == b"IDAT":
            parts.append(buf[pos + 8:pos + 8 + n])
        elif kind == b"IEND":
            break
        pos += 12 + n
    else:
        return None
    if not parts:
        return None
    try:
        if len(parts) == 1:
            raw = isal_zlib.decompress(parts[0], bufsize=expected)
        else:
            inflater = isal_zlib.decompressobj()
            raw = b"".join([inflater.decompress(p) for p in parts])
            if not inflater.eof:
                return None
    except (isal_zlib.error, ValueError):
        return None
    if len(raw) != expected:
        return None
    out = np.empty((h, stride), dtype=np.uint8)
    if not _png_unfilter(np.frombuffer(raw, dtype=np.uint8), h, stride, bpp, out):
        return None
    if depth == 16:
        return out.view(">u2").astype(np.uint16)
    return out


@njit(cache=True, nogil=True)
def _png_unfilter(raw, h, stride, bpp, out):
    """Undo PNG's per-row filters (None, Sub, Up, Average, Paeth) into out (h, stride); False on a bad type.

    One tight loop per filter type and row. None and Up rows vectorise. Sub, Average and
    Paeth rows need each pixel's left neighbour, so they run pixel by pixel; for 8-bit
    images that neighbour (and Paeth's upper-left one) is carried in a register rather
    than read back from the row just written, which would wait on the store every pixel.
    """
    for y in range(h):
        s = y * (stride + 1) + 1
        ft = raw[s - 1]
        cur = out[y]
        src = raw[s:s + stride]
        if ft == 0 or (y == 0 and ft == 2):
            for x in range(stride):
                cur[x] = src[x]
        elif ft == 2:
            prev = out[y - 1]
            for x in range(stride):
                cur[x] = src[x] + prev[x]          # stored as uint8: modulo 256
        elif ft == 1:
            if bpp == 1:
                a = 0
                for x in range(stride):
                    a = (src[x] + a) & 255
                    cur[x] = a
            else:
                for x in range(bpp):
                    cur[x] = src[x]
                for x in range(bpp, stride):
                    cur[x] = src[x] + cur[x - bpp]
        elif ft == 3:
            if bpp == 1:
                a = 0
                if y == 0:
                    for x in range(stride):
                        a = (src[x] + (a >> 1)) & 255
                        cur[x] = a
                else:
                    prev = out[y - 1]
                    for x in range(stride):
                        a = (src[x] + ((a + prev[x]) >> 1)) & 255
                        cur[x] = a
            else:
                for x in range(stride):
                    left = np.int32(cur[x - bpp]) if x >= bpp else np.int32(0)
                    up = np.int32(out[y - 1, x]) if y > 0 else np.int32(0)
                    cur[x] = (np.int32(src[x]) + ((left + up) >> 1)) & 255
        elif ft == 4:
            if y == 0:
                # Paeth with the row above all zero is Sub.
                for x in range(stride):
                    left = np.int32(cur[x - bpp]) if x >= bpp else np.int32(0)
                    cur[x] = (np.int32(src[x]) + left) & 255
            elif bpp == 1:
                prev = out[y - 1]
                a = np.int32(0)
                c = np.int32(0)
                for x in range(stride):
                    b = np.int32(prev[x])
                    pa = abs(b - c)
                    pb = abs(a - c)
                    pc = abs(a + b - 2 * c)
                    p = a if (pa <= pb and pa <= pc) else (b if pb <= pc else c)
                    a = (np.int32(src[x]) + p) & 255
                    cur[x] = a
                    c = b
            else:
                prev = out[y - 1]
                for x in range(stride):
                    a = np.int32(cur[x - bpp]) if x >= bpp else np.int32(0)
                    b = np.int32(prev[x])
                    c = np.int32(prev[x - bpp]) if x >= bpp else np.int32(0)
                    pa = abs(b - c)
                    pb = abs(a - c)
                    pc = abs(a + b - 2 * c)
                    p = a if (pa <= pb and pa <= pc) else (b if pb <= pc else c)
                    cur[x] = (np.int32(src[x]) + p) & 255
        else:
            return False
    return True
