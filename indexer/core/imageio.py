"""Reading and writing photos: the one place where bytes become pixels.

Every image of the project (uploads, datasets, masks) goes through `decode_image`, so that bad
input always ends the same way: an `ImageError` that says what is wrong, raised before any pixel
buffer is allocated where the header already tells (size, format) and after decoding otherwise.

Accepted formats (`ACCEPTED_FORMATS`): JPEG, PNG and WebP, decoded by OpenCV, and HEIC/HEIF (what
phones send by default), decoded by pillow-heif. Other images (TIFF, BMP, GIF, AVIF, ...) raise
`UnsupportedFormat`; bytes that are no image raise `ImageError`. Every format's declared size is
read from its header and checked against `MAX_IMAGE_PIXELS` before decoding.

OpenCV decodes a truncated JPEG or PNG without complaint (the missing rows come out grey), so
the container structure is walked here: a JPEG must reach its EOI marker, a PNG its IEND chunk, a
WebP its RIFF length.

Orientation: OpenCV turns JPEG, PNG and WebP upright by their EXIF orientation tag; libheif turns
HEIF upright by its `irot`/`imir` transforms (where cameras record the orientation of a HEIC; its
EXIF tag is informational). Every decoded photo is therefore upright, and sizes are reported
upright.

Reduced decode: with `max_side`, a JPEG larger than needed is decoded at 1/2, 1/4 or 1/8 scale by
libjpeg itself (the full-size pixels never exist); PNG (no scaled decoding in its format), WebP
and HEIF are decoded at full size and resized at once. Either way the result is a
`ReducedImage`, which remembers the photo's full size so that signatures keep reporting keypoints
in the photo's pixels.

Grey decode: with `grey`, the colour decode is turned grey (OpenCV's BGR → grey, the conversion
the signature makes itself) and freed at once, so that what a request keeps while SIFT's pyramid
is built is a third of it; the signature of the grey decode is the colour decode's, bit for bit
(docs/decisions/working-pixels.md).
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import cv2
import numpy as np

from indexer import MAX_IMAGE_PIXELS  # sets the OpenCV decode limit before cv2 is imported

JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
ACCEPTED_FORMATS = "JPEG, PNG, WebP or HEIC/HEIF"
# ISO-BMFF brands of HEVC-coded HEIF (HEIC); "mif1"/"msf1" alone are the generic HEIF brands.
HEIC_BRANDS = {b"heic", b"heix", b"hevc", b"hevx", b"heim", b"heis", b"hevm", b"hevs"}
HEIF_GENERIC_BRANDS = {b"mif1", b"msf1"}
# Images in formats the service refuses (magic -> name), so that they get 415, not "not an image".
UNSUPPORTED_MAGICS = (
    (b"II*\x00", "TIFF"), (b"MM\x00*", "TIFF"), (b"BM", "BMP"), (b"GIF87a", "GIF"), (b"GIF89a", "GIF"),
    (b"\x00\x00\x01\x00", "ICO"), (b"8BPS", "PSD"), (b"v/1\x01", "OpenEXR"), (b"#?RADIANCE", "Radiance HDR"),
    (b"\x00\x00\x00\x0cjP  ", "JPEG 2000"), (b"\xff\x4f\xff\x51", "JPEG 2000"), (b"\xff\x0a", "JPEG XL"),
    (b"\x00\x00\x00\x0cJXL ", "JPEG XL"), (b"qoif", "QOI"),
)
# Scaled JPEG decoding (libjpeg's scale_denom), largest first.
_REDUCED_FLAGS = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2))
# JPEG markers without a length field: TEM, RST0..7, SOI, EOI.
_STANDALONE_MARKERS = {0x01, *range(0xD0, 0xD8), 0xD8, 0xD9}
_SOF_MARKERS = {*range(0xC0, 0xD0)} - {0xC4, 0xC8, 0xCC}


class ImageError(ValueError):
    """The bytes are not a usable image (empty, not an image, truncated, too many pixels)."""


class TooManyPixels(ImageError):
    """The image's header declares more pixels than the limit (refused before decoding)."""


class UnsupportedFormat(ImageError):
    """The bytes are an image, but not in a format the service accepts."""


class ReducedImage(np.ndarray):
    """A photo decoded below its size: (h, w, 3) uint8 BGR pixels (or (h, w) grey, `grey_image`)
    plus `frame_size`, the photo's (width, height) upright. Views and copies are plain arrays again
    (a crop is another frame)."""

    frame_size: tuple[int, int]

    def __array_finalize__(self, obj) -> None:
        self.frame_size = None  # set by `_reduced` only; anything derived has no known frame


def _reduced(image: np.ndarray, frame_size: tuple[int, int]) -> np.ndarray:
    if (image.shape[1], image.shape[0]) == tuple(frame_size):
        return image
    reduced = image.view(ReducedImage)
    reduced.frame_size = (int(frame_size[0]), int(frame_size[1]))
    return reduced


def photo_size(image: np.ndarray) -> tuple[int, int]:
    """(width, height) of the photo `image` was decoded from: its `frame_size` after a reduced
    decode, else its own size."""
    frame = getattr(image, "frame_size", None)
    return tuple(frame) if frame else (int(image.shape[1]), int(image.shape[0]))


def reduction_factor(width: int, height: int, max_side: int | None) -> int:
    """The largest of 8, 4, 2 (else 1) that keeps the long side of a (width, height) photo decoded
    at 1/factor (libjpeg rounds up) at least `max_side` px, so that bringing it to the working size
    afterwards gives the same size as from the full photo. None = 1 (no working size)."""
    if max_side is None:
        return 1
    long_side = max(width, height)
    return next((f for f, _ in _REDUCED_FLAGS if math.ceil(long_side / f) >= max_side), 1)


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


def _webp_structure(data: bytes, name: str) -> tuple[int, int]:
    """Check the RIFF container and read the canvas size of a WebP from its VP8X, VP8 (lossy) or
    VP8L (lossless) header. Returns (width, height); raises ImageError when cut off or corrupt."""
    if len(data) < 30 or data[8:12] != b"WEBP":
        raise ImageError(f"{name}: not a WebP image (RIFF file of another kind, or cut off)")
    (riff_size,) = struct.unpack("<I", data[4:8])
    if riff_size + 8 > len(data):
        raise ImageError(f"{name}: truncated WebP ({len(data):,} of {riff_size + 8:,} bytes)")
    kind, body = data[12:16], data[20:]
    if kind == b"VP8X":
        width = 1 + int.from_bytes(body[4:7], "little")
        height = 1 + int.from_bytes(body[7:10], "little")
    elif kind == b"VP8 ":
        if body[3:6] != b"\x9d\x01\x2a":
            raise ImageError(f"{name}: corrupt WebP (no VP8 frame start code)")
        width, height = (v & 0x3FFF for v in struct.unpack("<HH", body[6:10]))
    elif kind == b"VP8L":
        if body[0] != 0x2F:
            raise ImageError(f"{name}: corrupt WebP (no VP8L signature)")
        (bits,) = struct.unpack("<I", body[1:5])
        width, height = 1 + (bits & 0x3FFF), 1 + ((bits >> 14) & 0x3FFF)
    else:
        raise ImageError(f"{name}: corrupt WebP (first chunk {kind!r})")
    return width, height


def _heif_brands(data: bytes) -> set[bytes]:
    """The major and compatible brands of an ISO-BMFF file's leading `ftyp` box (empty if none)."""
    if len(data) < 16 or data[4:8] != b"ftyp":
        return set()
    (box_size,) = struct.unpack(">I", data[:4])
    end = min(max(box_size, 16), len(data), 4096)
    return {data[8:12], *(data[i:i + 4] for i in range(16, end - 3, 4))}


def _decode_heif(data: bytes, name: str, max_side: int | None) -> np.ndarray:
    """HEIC/HEIF through pillow-heif: the primary image's declared size is checked before
    decoding; libheif applies its rotation and mirroring (upright, like OpenCV's JPEG)."""
    import pillow_heif

    try:
        heif = pillow_heif.open_heif(data, convert_hdr_to_8bit=True, bgr_mode=True)
        width, height = heif.size
    except (ValueError, EOFError, SyntaxError, RuntimeError) as error:
        raise ImageError(f"{name}: cannot read HEIF image ({str(error).strip()})") from None
    _check_pixels(width, height, name)
    try:
        pixels = np.asarray(heif)
    except (ValueError, EOFError, SyntaxError, RuntimeError) as error:
        raise ImageError(f"{name}: cannot decode HEIF image ({str(error).strip()})") from None
    except MemoryError:
        raise ImageError(f"{name}: cannot decode HEIF image (out of memory)") from None
    if pixels.ndim == 2 or (pixels.ndim == 3 and pixels.shape[2] == 1):
        image = cv2.cvtColor(pixels.reshape(pixels.shape[:2]), cv2.COLOR_GRAY2BGR)
    elif pixels.ndim == 3 and pixels.shape[2] in (3, 4) and pixels.dtype == np.uint8:
        image = np.ascontiguousarray(pixels[:, :, :3])
    else:
        raise ImageError(f"{name}: unsupported HEIF pixel layout {pixels.dtype} {pixels.shape}")
    del pixels, heif
    return _resize_reduced(image, max_side)


def _resize_reduced(image: np.ndarray, max_side: int | None) -> np.ndarray:
    """A full-size decode brought down by `reduction_factor` (area interpolation, libjpeg's
    rounded-up size), as a ReducedImage; unchanged when no reduction applies."""
    height, width = image.shape[:2]
    factor = reduction_factor(width, height, max_side)
    if factor == 1:
        return image
    size = (math.ceil(width / factor), math.ceil(height / factor))
    return _reduced(cv2.resize(image, size, interpolation=cv2.INTER_AREA), (width, height))


def _unsupported(data: bytes) -> str | None:
    """The name of a refused image format the bytes are in, or None."""
    for magic, kind in UNSUPPORTED_MAGICS:
        if data.startswith(magic):
            return kind
    return "AVIF" if _heif_brands(data) & {b"avif", b"avis"} else None


def _imdecode(data: bytes, name: str, flags: int) -> np.ndarray:
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as error:  # OpenCV's own pixel limit, or a decoder failure
        raise ImageError(f"{name}: cannot decode image ({str(error).strip().splitlines()[-1]})") from None
    if image is None:
        raise ImageError(f"{name}: cannot decode image (corrupt or unsupported data)")
    return image


def _decode(data: bytes, name: str, flags: int, max_side: int | None = None) -> np.ndarray:
    """Check the container and the declared size, then decode; with `max_side` (colour only) a
    photo larger than needed comes back reduced (`reduction_factor`)."""
    if not data:
        raise ImageError(f"{name}: empty file (0 bytes)")
    size: tuple[int, int] | None = None
    if data.startswith(JPEG_MAGIC):
        size = _jpeg_structure(data, name)
    elif data.startswith(PNG_MAGIC):
        size = _png_structure(data, name)
    elif data.startswith(b"RIFF") and data[8:12] == b"WEBP":
        size = _webp_structure(data, name)
    elif _heif_brands(data) & (HEIC_BRANDS | HEIF_GENERIC_BRANDS) and not _heif_brands(data) & {b"avif", b"avis"}:
        image = _decode_heif(data, name, max_side)
        if flags == cv2.IMREAD_GRAYSCALE:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        _check_pixels(*photo_size(image), name)
        return image
    elif (kind := _unsupported(data)) is not None:
        raise UnsupportedFormat(f"{name}: {kind} images are not accepted (send {ACCEPTED_FORMATS})")
    else:
        raise ImageError(f"{name}: not an image (expected {ACCEPTED_FORMATS}, got bytes {data[:8]!r})")
    if size is not None:
        _check_pixels(*size, name)
    factor = reduction_factor(*size, max_side) if size is not None and flags == cv2.IMREAD_COLOR else 1
    if factor > 1 and data.startswith(JPEG_MAGIC):
        image = _imdecode(data, name, dict(_REDUCED_FLAGS)[factor])
        width, height = size
        # libjpeg decodes at ceil(side / factor); EXIF orientation may have turned the photo.
        upright = (width, height) if image.shape[0] == math.ceil(height / factor) else (height, width)
        return _reduced(image, upright)
    image = _imdecode(data, name, flags)
    _check_pixels(image.shape[1], image.shape[0], name)
    return _resize_reduced(image, max_side) if flags == cv2.IMREAD_COLOR else image


def grey_image(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 BGR -> (H, W) uint8 grey by OpenCV's BGR → grey (what a signature reads),
    keeping a `ReducedImage`'s photo size; (H, W) grey comes back as it is."""
    if image.ndim == 2:
        return image
    return _reduced(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), photo_size(image))


def decode_image(data: bytes, *, name: str = "upload", max_side: int | None = None,
                 grey: bool = False) -> np.ndarray:
    """Decode image bytes to (H, W, 3) uint8 BGR, upright. Raises ImageError with a clear message
    (UnsupportedFormat for an image in a refused format, TooManyPixels over the cap).

    With `max_side` (a signature's working size), a photo whose long side is at least twice that
    comes back reduced by 2, 4 or 8 (long side still >= max_side), as a `ReducedImage` whose
    `frame_size` is the photo's size (`photo_size`). None decodes at full size. With `grey`, the
    result is that decode's (H, W) grey (`grey_image`), its colour pixels already freed.
    """
    image = _decode(bytes(data), name, cv2.IMREAD_COLOR, max_side)
    return grey_image(image) if grey else image


def _read_bytes(path: str | Path) -> bytes:
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise ImageError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ImageError(f"{path}: is a directory, not an image") from None
    except OSError as error:
        raise ImageError(f"{path}: cannot read ({error.strerror})") from None


def read_image(path: str | Path, *, max_side: int | None = None, grey: bool = False) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 BGR (`decode_image`, reduced with `max_side`, (H, W)
    grey with `grey`). Raises ImageError with a clear message."""
    return decode_image(_read_bytes(path), name=str(path), max_side=max_side, grey=grey)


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
