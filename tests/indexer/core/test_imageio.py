"""indexer.core.imageio: every way an upload can be unusable ends in an ImageError that says why."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from indexer import MAX_IMAGE_PIXELS
from indexer.core.imageio import ImageError, decode_image, encode_jpeg, read_image, read_mask, write_jpeg, write_png


def _photo(seed: int = 0, shape=(120, 160, 3)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 255, shape, dtype=np.uint8), (0, 0), 2)


def _png(image: np.ndarray) -> bytes:
    return cv2.imencode(".png", image)[1].tobytes()


def test_jpeg_and_png_decode_to_bgr_uint8(tmp_path):
    image = _photo()
    path = write_jpeg(tmp_path / "a.jpg", image, quality=95)
    decoded = read_image(path)
    assert decoded.shape == image.shape and decoded.dtype == np.uint8
    assert np.abs(decoded.astype(int) - image.astype(int)).mean() < 3
    grey = decode_image(_png(image[..., 0]))
    assert grey.shape == image.shape and (grey[..., 0] == image[..., 0]).all()


def test_jpeg_with_bytes_after_its_end_marker_still_decodes():
    data = encode_jpeg(_photo()) + b"camera trailer data"
    assert decode_image(data).shape == (120, 160, 3)


@pytest.mark.parametrize("data, message", [
    (b"", "empty"),
    (b"hello, this is not a picture at all", "not an image"),
    (b"%PDF-1.4\n" + bytes(200), "not an image"),
])
def test_empty_and_non_image_bytes_are_refused(data, message):
    with pytest.raises(ImageError, match=message) as caught:
        decode_image(data, name="upload.jpg")
    assert "upload.jpg" in str(caught.value)


def test_truncated_jpeg_is_refused():
    """Some libjpeg builds decode a cut JPEG into grey rows without error; the walk catches it."""
    data = encode_jpeg(_photo(1, (480, 640, 3)))
    cut = data[: len(data) // 2]
    with pytest.raises(ImageError, match="truncated JPEG"):
        decode_image(cut)
    with pytest.raises(ImageError, match="truncated JPEG"):
        decode_image(data[:-2])  # only the end-of-image marker missing


def test_truncated_png_is_refused():
    data = _png(_photo(2))
    for cut in (len(data) // 2, len(data) - 6):
        with pytest.raises(ImageError, match="truncated PNG"):
            decode_image(data[:cut])


def _with_png_size(data: bytes, width: int, height: int) -> bytes:
    """The same PNG with its IHDR claiming another size (CRC updated)."""
    ihdr = bytearray(data[16:29])
    ihdr[0:8] = struct.pack(">II", width, height)
    crc = struct.pack(">I", zlib.crc32(b"IHDR" + bytes(ihdr)) & 0xFFFFFFFF)
    return data[:16] + bytes(ihdr) + crc + data[33:]


def test_too_many_pixels_is_refused_before_decoding():
    side = int(MAX_IMAGE_PIXELS**0.5) + 10
    huge_png = _with_png_size(_png(_photo()), side, side)
    with pytest.raises(ImageError, match="too many pixels"):
        decode_image(huge_png)
    jpeg = bytearray(encode_jpeg(_photo()))
    sof = jpeg.find(b"\xff\xc0")
    jpeg[sof + 5:sof + 9] = struct.pack(">HH", 60000, 60000)
    with pytest.raises(ImageError, match="too many pixels"):
        decode_image(bytes(jpeg))


def test_read_image_reports_missing_files_and_read_mask_returns_none(tmp_path):
    with pytest.raises(ImageError, match="no such file"):
        read_image(tmp_path / "missing.jpg")
    assert read_mask(tmp_path / "missing_mask.png") is None
    mask = np.zeros((30, 40), np.uint8)
    mask[5:20, 10:30] = 255
    write_png(tmp_path / "m.png", mask)
    assert (read_mask(tmp_path / "m.png") == mask).all()
    assert issubclass(ImageError, ValueError)
