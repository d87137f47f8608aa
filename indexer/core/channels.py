"""The one channel of a colour photo that the detector and the descriptor read.

SIFT (and every descriptor here) reads one 8-bit channel. ``grey`` is the photo's intensity
(OpenCV's BGR → grey): under grazing light a photo of plated or furrowed bark is mostly the
relief's cast shadows there. ``red-chromaticity`` is R / (R + G + B): under light of one colour,
shading and cast shadows scale R, G and B alike, so the ratio keeps the bark's colour (plates,
moss, lichen) where intensity keeps the shadows (docs/decisions/chromaticity-channel.md).

The ratio is stretched to 0–255 between the photo's own 1st and 99th percentiles (over its bark
when a mask is given): between those percentiles the ratio spans 0.034 to 0.203 from one photo
of the registry's bark to another (`benchmarks/chromaticity_spread.py`), so one fixed mapping
wide enough for every bark would leave the least coloured (lenticel) 35 grey levels; the stretch
also absorbs much of a change of the light's colour, which moves every ratio of a photo alike.
A photo has no chromaticity when every pixel has R = G = B (what a grey photo decodes to):
`PhotoWithoutColour`, raised before any detection.
"""

from __future__ import annotations

import cv2
import numpy as np

from indexer.core.imageio import ImageError

GREY = "grey"
RED_CHROMATICITY = "red-chromaticity"
CHANNELS = (GREY, RED_CHROMATICITY)
# The percentiles of the ratio stretched to 0 and 255 (the rest is clipped: specks, glare).
STRETCH_PERCENTILES = (1.0, 99.0)


class PhotoWithoutColour(ImageError):
    """A grey photo (one channel, or R = G = B everywhere) sent where a colour channel is read."""


def check_channel(channel: str) -> None:
    """ValueError unless `channel` is one of `CHANNELS`."""
    if channel not in CHANNELS:
        raise ValueError(f"unknown channel {channel!r}; expected one of {', '.join(CHANNELS)}")


def needs_colour(channel: str) -> bool:
    """Whether `channel` is computed from colour: a photo must then be decoded in colour, not grey."""
    check_channel(channel)
    return channel != GREY


def has_colour(image: np.ndarray) -> bool:
    """Whether a decoded photo (H, W, 3) u8 BGR holds any colour: False for (H, W) or (H, W, 1)
    grey and for three equal channels (a grey JPEG or PNG decoded in colour)."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        return False
    return not (np.array_equal(image[:, :, 0], image[:, :, 1]) and np.array_equal(image[:, :, 1], image[:, :, 2]))


def require_colour(image: np.ndarray, name: str = "photo") -> None:
    """Raise `PhotoWithoutColour` when the decoded photo has no colour (`has_colour`): a cheap
    check (two comparisons of its channels) made before any costly work."""
    if not has_colour(image):
        raise PhotoWithoutColour(f"{name}: the photo has no colour (grey only); this service describes the bark's "
                                 "red chromaticity, so send the camera's colour photo")


def red_chromaticity(image: np.ndarray, bark: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) u8 BGR -> (H, W) u8: R / (R + G + B) (each + 1, so that black is defined),
    stretched to 0–255 between its `STRETCH_PERCENTILES` over the pixels of `bark` ((H, W), non-zero
    = bark; None, another shape (a reduced decode's full-size mask) or no bark pixel: all). Raises `PhotoWithoutColour` for a grey photo."""
    require_colour(image)
    rgb = np.asarray(image).astype(np.float32) + 1.0
    ratio = rgb[:, :, 2] / rgb.sum(axis=2)
    del rgb
    sample = ratio
    bark = None if bark is None else np.asarray(bark)
    if bark is not None and bark.ndim == 3:
        bark = bark[:, :, 0]
    if bark is not None and bark.shape == ratio.shape and np.any(bark):
        sample = ratio[bark > 0]
    low, high = np.percentile(sample, STRETCH_PERCENTILES)
    return np.clip((ratio - low) / max(high - low, 1e-6) * 255.0, 0, 255).astype(np.uint8)


def photo_channel(image: np.ndarray, channel: str = GREY, bark: np.ndarray | None = None) -> np.ndarray:
    """The (H, W) u8 channel `channel` of a decoded photo (H, W, 3) u8 BGR. ``grey`` also takes a
    grey photo (H, W) or (H, W, 1) as it is; ``red-chromaticity`` needs colour
    (`PhotoWithoutColour` otherwise) and stretches over `bark` ((H, W) mask) when given."""
    check_channel(channel)
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {image.dtype}")
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (1, 3))):
        raise ValueError(f"image must be (H, W) grey or (H, W, 3) BGR, got shape {image.shape}")
    if channel == RED_CHROMATICITY:
        return red_chromaticity(image, bark)
    if image.ndim == 2:
        return image
    if image.shape[2] == 1:
        return image[:, :, 0]
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
