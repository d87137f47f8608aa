"""indexer.core.imageio: every way an upload can be unusable ends in an ImageError that says why."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from indexer import MAX_IMAGE_PIXELS
from indexer.core.imageio import (
    ImageError,
    ReducedImage,
    TooManyPixels,
    UnsupportedFormat,
    decode_image,
    encode_jpeg,
    photo_size,
    read_image,
    read_mask,
    reduction_factor,
    write_jpeg,
    write_png,
)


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


# ------------------------------------------------------------------ WebP, HEIC and refused formats


def _pil_bytes(image: np.ndarray, kind: str, orientation: int | None = None, **options) -> bytes:
    """BGR (H, W, 3) u8 -> bytes of `kind` ("JPEG", "PNG", "WEBP", "HEIF") written by Pillow (HEIF
    by pillow-heif's plugin), with an EXIF orientation tag when given."""
    import io

    import pillow_heif
    from PIL import Image

    pillow_heif.register_heif_opener()
    if orientation is not None:
        exif = Image.Exif()
        exif[0x0112] = orientation
        options["exif"] = exif.tobytes()
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image[..., ::-1])).save(buffer, kind, **options)
    return buffer.getvalue()


@pytest.mark.parametrize("kind, options, tolerance", [
    ("WEBP", {"lossless": True}, 0.01), ("WEBP", {"quality": 90}, 6), ("HEIF", {"quality": 90}, 6),
])
def test_webp_and_heic_decode_to_bgr_uint8(kind, options, tolerance):
    image = _photo(3, (96, 128, 3))
    decoded = decode_image(_pil_bytes(image, kind, **options), name=f"a.{kind.lower()}")
    assert decoded.shape == image.shape and decoded.dtype == np.uint8
    assert np.abs(decoded.astype(int) - image.astype(int)).mean() <= tolerance


@pytest.mark.parametrize("kind", ["JPEG", "PNG", "WEBP", "HEIF"])
def test_every_format_is_turned_upright_like_opencv_turns_a_jpeg(kind):
    """EXIF orientation 6 (the camera was turned a quarter clockwise): OpenCV turns JPEG, PNG and
    WebP upright; pillow-heif writes the orientation as HEIF's irot transform, which libheif
    applies. Every format must come out as the JPEG does."""
    image = np.zeros((48, 96, 3), np.uint8)
    image[:, :24] = (40, 160, 250)  # a band on the left edge of the sensor image
    jpeg = decode_image(_pil_bytes(image, "JPEG", orientation=6, quality=95))
    assert jpeg.shape == (96, 48, 3)  # turned
    assert jpeg[:20, :, 2].mean() > 200 and jpeg[30:, :, 2].mean() < 40  # the band is now on top
    decoded = decode_image(_pil_bytes(image, kind, orientation=6, **({} if kind == "PNG" else {"quality": 95})))
    assert decoded.shape == jpeg.shape
    assert np.abs(decoded.astype(int) - jpeg.astype(int)).mean() < 8


@pytest.mark.parametrize("encode, kind", [
    (lambda image: cv2.imencode(".bmp", image)[1].tobytes(), "BMP"),
    (lambda image: cv2.imencode(".tiff", image)[1].tobytes(), "TIFF"),
    (lambda image: b"GIF89a" + struct.pack("<HH", 160, 120) + bytes(64), "GIF"),
    (lambda image: struct.pack(">I", 28) + b"ftypavif\x00\x00\x00\x00avifmif1miaf" + bytes(64), "AVIF"),
])
def test_images_in_other_formats_are_unsupported_and_name_the_accepted_ones(encode, kind):
    with pytest.raises(UnsupportedFormat) as caught:
        decode_image(encode(_photo()), name="upload.img")
    message = str(caught.value)
    assert kind in message and "upload.img" in message
    assert all(name in message for name in ("JPEG", "PNG", "WebP", "HEIC"))


def test_riff_and_iso_media_files_that_are_no_images_are_plain_image_errors():
    wave = b"RIFF" + struct.pack("<I", 36) + b"WAVEfmt " + bytes(28)
    mp4 = struct.pack(">I", 24) + b"ftypisom\x00\x00\x02\x00isomiso2" + bytes(64)
    for data in (wave, mp4):
        with pytest.raises(ImageError) as caught:
            decode_image(data)
        assert not isinstance(caught.value, UnsupportedFormat)


def _webp_with_size(data: bytes, width: int, height: int) -> bytes:
    """A lossy or lossless WebP whose frame header declares another size."""
    out = bytearray(data)
    if out[12:16] == b"VP8 ":
        out[26:30] = struct.pack("<HH", width, height)
    else:
        (bits,) = struct.unpack("<I", out[21:25])
        out[21:25] = struct.pack("<I", (width - 1) | ((height - 1) << 14) | (bits & ~0x0FFFFFFF))
    return bytes(out)


def test_webp_and_heic_pixel_cap_is_checked_from_the_header_before_decoding():
    image = _photo(4, (64, 96, 3))
    for options in ({"quality": 80}, {"lossless": True}):
        webp = _pil_bytes(image, "WEBP", **options)
        with pytest.raises(TooManyPixels, match="16000x16000"):
            decode_image(_webp_with_size(webp, 16000, 16000))
    extended = _pil_bytes(image, "WEBP", orientation=1, quality=80)  # EXIF makes it a VP8X file
    assert extended[12:16] == b"VP8X"
    canvas = bytearray(extended)
    canvas[24:30] = (9999).to_bytes(3, "little") * 2
    with pytest.raises(TooManyPixels, match="10000x10000"):
        decode_image(bytes(canvas))
    heic = bytearray(_pil_bytes(image, "HEIF", quality=80))
    ispe = heic.find(b"ispe")  # the image spatial extents property: width, height
    heic[ispe + 8:ispe + 16] = struct.pack(">II", 20000, 20000)
    with pytest.raises(TooManyPixels, match="20000x20000"):
        decode_image(bytes(heic), name="big.heic")


def test_truncated_webp_and_heic_are_refused():
    image = _photo(5, (96, 128, 3))
    webp = _pil_bytes(image, "WEBP", quality=90)
    with pytest.raises(ImageError, match="truncated WebP"):
        decode_image(webp[: len(webp) // 2])
    heic = _pil_bytes(image, "HEIF", quality=90)
    with pytest.raises(ImageError, match="HEIF"):
        decode_image(heic[: len(heic) // 2])


# ------------------------------------------------------------------ reduced decoding


@pytest.mark.parametrize("width, height, max_side, factor", [
    (4001, 3000, 1600, 2), (4000, 3000, 501, 4), (4000, 3000, 500, 8), (3198, 2400, 1600, 1),
    (3200, 2400, 1600, 2), (640, 480, 64, 8), (4000, 3000, None, 1),
])
def test_reduction_factor_is_the_largest_keeping_the_long_side_at_least_max_side(width, height, max_side, factor):
    assert reduction_factor(width, height, max_side) == factor
    if max_side is not None:
        assert -(-max(width, height) // factor) >= max_side


def test_a_large_jpeg_is_decoded_reduced_and_remembers_its_full_size():
    image = _photo(6, (1200, 1601, 3))
    data = encode_jpeg(image, quality=95)
    full = decode_image(data)
    reduced = decode_image(data, max_side=400)
    assert isinstance(reduced, ReducedImage) and reduced.shape == (300, 401, 3)  # 1/4, rounded up
    assert photo_size(reduced) == (1601, 1200) == photo_size(full)
    expected = cv2.resize(full, (401, 300), interpolation=cv2.INTER_AREA)
    assert np.abs(reduced.astype(int) - expected.astype(int)).mean() < 5  # libjpeg scales in the DCT
    assert photo_size(reduced[10:50, 10:90]) == (80, 40)  # a crop is a frame of its own
    assert decode_image(data, max_side=1600).shape == full.shape  # not larger than needed: as it is


def test_a_turned_jpeg_reduced_reports_its_upright_size():
    image = _photo(7, (600, 800, 3))
    reduced = decode_image(_pil_bytes(image, "JPEG", orientation=6, quality=95), max_side=200)
    assert reduced.shape == (200, 150, 3)
    assert photo_size(reduced) == (600, 800)


@pytest.mark.parametrize("kind", ["PNG", "WEBP", "HEIF"])
def test_png_webp_and_heic_are_resized_after_a_full_decode(kind):
    image = _photo(8, (480, 641, 3))
    data = _pil_bytes(image, kind, **({} if kind == "PNG" else {"quality": 92}))
    reduced = decode_image(data, max_side=160)
    assert reduced.shape == (120, 161, 3) and photo_size(reduced) == (641, 480)
    expected = cv2.resize(image, (161, 120), interpolation=cv2.INTER_AREA)
    assert np.abs(reduced.astype(int) - expected.astype(int)).mean() < 4
