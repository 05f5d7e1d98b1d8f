"""The x-y scan's PNG writer (pkmcal.common.images.encode_png) and the fast decoder on any PNG.

encode_png must write plain PNGs that libpng (cv2.imdecode) reads back pixel for pixel, with
every row Up-filtered (the property the decoder's speed rests on); the fast decoder must give
libpng's pixels on whatever libpng writes (its adaptive filters choose Sub, Average and Paeth
rows on images of any content), so that older sessions and other tools' files still read right.
"""

import struct
import zlib

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pkmcal.common.images import decode_grey_png, encode_png, read_image

SHAPES = st.tuples(st.integers(1, 40), st.integers(1, 40))
IMAGES = st.one_of(
    SHAPES.flatmap(lambda s: arrays(np.uint8, s)),
    SHAPES.flatmap(lambda s: arrays(np.uint16, s)),
)


def libpng(data):
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


def row_filters(data):
    """The filter type byte of every row of an 8/16-bit greyscale PNG."""
    w, h, depth = struct.unpack(">IIB", data[16:25])
    pos, idat = 33, b""
    while data[pos + 4:pos + 8] != b"IEND":
        n = struct.unpack(">I", data[pos:pos + 4])[0]
        if data[pos + 4:pos + 8] == b"IDAT":
            idat += data[pos + 8:pos + 8 + n]
        pos += 12 + n
    raw = np.frombuffer(zlib.decompress(idat), np.uint8)
    return raw.reshape(h, w * depth // 8 + 1)[:, 0]


@settings(max_examples=60, deadline=None)
@given(img=IMAGES, compression=st.sampled_from([0, 1, 6, 9]), flat=st.booleans())
def test_encoded_images_read_back_exactly_with_libpng_and_the_fast_decoder(img, compression, flat):
    data = encode_png(img, compression=compression, mostly_flat=flat)
    ref = libpng(data)
    assert ref.dtype == img.dtype and np.array_equal(ref, img)
    out = decode_grey_png(data)
    assert out is not None and out.dtype == img.dtype and np.array_equal(out, img)
    assert (row_filters(data) == 2).all()                    # Up on every row


@settings(max_examples=40, deadline=None)
@given(img=IMAGES, level=st.sampled_from([1, 3, 9]),
       strategy=st.sampled_from([cv2.IMWRITE_PNG_STRATEGY_DEFAULT, cv2.IMWRITE_PNG_STRATEGY_FILTERED,
                                 cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY, cv2.IMWRITE_PNG_STRATEGY_RLE]))
def test_the_fast_decoder_reads_what_libpng_writes(img, level, strategy):
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, level, cv2.IMWRITE_PNG_STRATEGY, strategy])
    assert ok
    out = decode_grey_png(buf)
    assert out is not None and np.array_equal(out, img)


def test_a_camera_image_written_by_opencv_uses_the_slow_filters_and_still_decodes():
    """A blurred noisy view like the simulated camera's: libpng picks Average / Paeth rows."""
    rng = np.random.default_rng(4)
    base = np.kron(np.indices((6, 5)).sum(axis=0) % 2 * 150 + 30, np.ones((40, 40))).astype(np.float32)
    img = np.clip(cv2.GaussianBlur(base, (0, 0), 2.0) + rng.normal(0, 3, base.shape), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1,
                                        cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY])
    data = buf.tobytes()
    assert set(row_filters(data).tolist()) & {3, 4}
    assert np.array_equal(decode_grey_png(data), img)
    ours = encode_png(img)
    assert np.array_equal(decode_grey_png(ours), img) and (row_filters(ours) == 2).all()


def test_other_images_go_to_opencv_and_bad_options_are_refused(tmp_path):
    colour = np.dstack([np.arange(60, dtype=np.uint8).reshape(6, 10)] * 3)
    data = encode_png(colour)
    assert decode_grey_png(data) is None and np.array_equal(libpng(data), colour)
    (tmp_path / "c.png").write_bytes(data)
    assert np.array_equal(read_image(tmp_path / "c.png"), colour)
    with pytest.raises(ValueError, match="compression must be a PNG compression level 0 to 9, got 10"):
        encode_png(colour[..., 0], compression=10)
    with pytest.raises(ValueError, match="compression must be a PNG compression level 0 to 9, got True"):
        encode_png(colour[..., 0], compression=True)
    with pytest.raises(ValueError, match=r"cannot write an image of shape \(6, 10, 2\) and dtype uint8"):
        encode_png(colour[..., :2])


def test_a_mostly_flat_image_is_stored_in_few_bytes():
    rng = np.random.default_rng(1)
    img = np.full((875, 700), 37, np.uint8)
    img[200:300, 300:400] = rng.integers(0, 256, (100, 100), dtype=np.uint8)
    flat = encode_png(img, mostly_flat=True)
    assert np.array_equal(decode_grey_png(flat), img)
    assert len(flat) < len(encode_png(img)) / 4
