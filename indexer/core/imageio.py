"""Reading and writing photos: the one place where bytes become pixels.

Every image of the project (uploads, datasets, masks) goes through `decode_image`, so that bad
input always ends the same way: an `ImageError` that says what is wrong, raised before any pixel
buffer is allocated where the header already tells (size, format) and after decoding otherwise.

OpenCV decodes a truncated JPEG or PNG without complaint (the missing rows come out grey), so
the container structure is walked here: a JPEG must reach its EOI marker, a PNG its IEND chunk.
"""

from __future__ import annotations

import struct
from pathlib import Path

from indexer import MAX_IMAGE_PIXELS  # sets the OpenCV decode limit before cv2 is imported

import cv2
import numpy as np

JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# Other formats OpenCV reads; these are decoded without a container check.
OTHER_MAGICS = (b"BM", b"II*\x00", b"MM\x00*", b"RIFF")
# JPEG markers without a length field: TEM, RST0..7, SOI, EOI.
_STANDALONE_MARKERS = {0x01, *range(0xD0, 0xD8), 0xD8, 0xD9}
_SOF_MARKERS = {*range(0xC0, 0xD0)} - {0xC4, 0xC8, 0xCC}


class ImageError(ValueError):
    """The bytes are not a usable image (empty, not an image, truncated, too many pixels)."""


class TooManyPixels(ImageError):
    """The image's header declares more pixels than the limit (refused before decoding)."""


class UnsupportedFormat(ImageError):
    """The bytes are an image, but not in a format the service accepts."""


def _jpeg_structure(data: bytes, name: str) -> tuple[int, int] | None:
    """Walk the JPEG segments up to EOI. Returns (width, height) from the frame header, or None
    when the file has no frame header; raises ImageError when the file ends before EOI."""
    size: tuple[int, int] | None = None
    pos, n = 2, len(data)
    while True:
        # Find the next marker (0xFF followed by a marker code; 0xFF fill bytes are allowed).
        if pos >= n:
            raise ImageError(f"{name}: truncated JPEG (ends before the end-of-image marker)")
        if data[pos] != 0xFF:
            raise ImageError(f"{name}: corrupt JPEG (expected a marker at byte {pos})")
        while pos < n and data[pos] == 0xFF:
            pos += 1
        if pos >= n:
            raise ImageError(f"{name}: truncated JPEG (ends before the end-of-image marker)")
        marker = data[pos]
        pos += 1
        if marker == 0xD9:
            return size
        if marker in _STANDALONE_MARKERS:
            continue
        if pos + 2 > n:
            raise ImageError(f"{name}: truncated JPEG (segment header cut off)")
        (length,) = struct.unpack(">H", data[pos:pos + 2])
        if length < 2 or pos + length > n:
            raise ImageError(f"{name}: truncated JPEG (segment of {length} bytes cut off)")
        if marker in _SOF_MARKERS and length >= 7:
            height, width = struct.unpack(">HH", data[pos + 3:pos + 7])
            size = (width, height)
        pos += length
        if marker == 0xDA:  # start of scan: entropy-coded data runs to the next real marker
            while True:
                pos = data.find(b"\xff", pos)
                if pos < 0 or pos + 1 >= n:
                    raise ImageError(f"{name}: truncated JPEG (image data ends before the end-of-image marker)")
                following = data[pos + 1]
                if following == 0x00 or 0xD0 <= following <= 0xD7 or following == 0xFF:
                    pos += 1 if following == 0xFF else 2
                    continue
                break


def _png_structure(data: bytes, name: str) -> tuple[int, int]:
    """Walk the PNG chunks up to IEND. Returns (width, height); raises ImageError when cut off."""
    pos, n = len(PNG_MAGIC), len(data)
    size: tuple[int, int] | None = None
    while True:
        if pos + 8 > n:
            raise ImageError(f"{name}: truncated PNG (ends before the IEND chunk)")
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        if pos + 12 + length > n:
            raise ImageError(f"{name}: truncated PNG (chunk {kind!r} cut off)")
        if kind == b"IHDR" and length >= 8:
            size = struct.unpack(">II", data[pos + 8:pos + 16])
        if kind == b"IEND":
            if size is None:
                raise ImageError(f"{name}: corrupt PNG (no IHDR chunk)")
            return size
        pos += 12 + length


def _check_pixels(width: int, height: int, name: str) -> None:
    if width * height > MAX_IMAGE_PIXELS:
        raise TooManyPixels(
            f"{name}: too many pixels ({width}x{height} = {width * height:,}; "
            f"the limit is {MAX_IMAGE_PIXELS:,})"
        )
    if width == 0 or height == 0:
        raise ImageError(f"{name}: image has no pixels ({width}x{height})")


def _decode(data: bytes, name: str, flags: int) -> np.ndarray:
    if not data:
        raise ImageError(f"{name}: empty file (0 bytes)")
    if data.startswith(JPEG_MAGIC):
        size = _jpeg_structure(data, name)
        if size is not None:
            _check_pixels(*size, name)
    elif data.startswith(PNG_MAGIC):
        _check_pixels(*_png_structure(data, name), name)
    elif not data.startswith(OTHER_MAGICS):
        raise ImageError(f"{name}: not an image (expected JPEG or PNG, got bytes {data[:8]!r})")
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as error:  # OpenCV's own pixel limit, or a decoder failure
        raise ImageError(f"{name}: cannot decode image ({str(error).strip().splitlines()[-1]})") from None
    if image is None:
        raise ImageError(f"{name}: cannot decode image (corrupt or unsupported data)")
    _check_pixels(image.shape[1], image.shape[0], name)
    return image


def decode_image(data: bytes, *, name: str = "upload") -> np.ndarray:
    """Decode image bytes to (H, W, 3) uint8 BGR. Raises ImageError with a clear message."""
    return _decode(bytes(data), name, cv2.IMREAD_COLOR)


def _read_bytes(path: str | Path) -> bytes:
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise ImageError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ImageError(f"{path}: is a directory, not an image") from None
    except OSError as error:
        raise ImageError(f"{path}: cannot read ({error.strerror})") from None


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 BGR. Raises ImageError with a clear message."""
    return decode_image(_read_bytes(path), name=str(path))


def read_mask(path: str | Path) -> np.ndarray | None:
    """Read a mask PNG as (H, W) uint8 (255 = bark), or None when the file does not exist."""
    if not Path(path).exists():
        return None
    return _decode(_read_bytes(path), str(path), cv2.IMREAD_GRAYSCALE)


def encode_jpeg(image: np.ndarray, quality: int = 92) -> bytes:
    """(H, W, 3) or (H, W) uint8 -> JPEG bytes (baseline, deterministic for the same pixels)."""
    ok, buffer = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ImageError("cannot encode JPEG")
    return buffer.tobytes()


def write_jpeg(path: str | Path, image: np.ndarray, quality: int = 92) -> Path:
    """Write (H, W, 3) BGR or (H, W) grey uint8 as a JPEG file. Returns the path."""
    path = Path(path)
    path.write_bytes(encode_jpeg(image, quality))
    return path


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write (H, W, 3) BGR or (H, W) grey uint8 as a PNG file. Returns the path."""
    ok, buffer = cv2.imencode(".png", image)
    if not ok:
        raise ImageError(f"{path}: cannot encode PNG")
    path = Path(path)
    path.write_bytes(buffer.tobytes())
    return path
