"""The one channel a photo's signature reads: grey as before, or the red chromaticity, which
shading and cast shadows of one light's colour leave nearly alone; a grey photo has none."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from indexer.core.channels import (
    CHANNELS,
    GREY,
    RED_CHROMATICITY,
    PhotoWithoutColour,
    has_colour,
    needs_colour,
    photo_channel,
)
from indexer.core.imageio import ImageError


def _shading(shape: tuple[int, int]) -> np.ndarray:
    """(H, W) f32 in (0, 1]: a smooth light falloff with a dark band across it, as a ridge's cast
    shadow of the same light."""
    h, w = shape
    x, y = np.linspace(0, 1, w)[None, :], np.linspace(0, 1, h)[:, None]
    field = 0.35 + 0.65 * np.exp(-((x - 0.3) ** 2 + (y - 0.6) ** 2) / 0.15)
    field = field * np.where((x > 0.55) & (x < 0.7), 0.3, 1.0)
    return cv2.GaussianBlur(field.astype(np.float32), (0, 0), 3)


@pytest.mark.parametrize("channel", CHANNELS)
def test_every_channel_is_one_uint8_plane_of_the_photo_s_size(crop, channel):
    image, _ = crop
    plane = photo_channel(image, channel)
    assert plane.shape == image.shape[:2] and plane.dtype == np.uint8
    assert plane.std() > 10  # the bark's texture, not a flat plane


def test_grey_is_opencv_s_grey_and_a_grey_photo_passes_as_it_is(crop):
    image, _ = crop
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    assert np.array_equal(photo_channel(image, GREY), grey)
    assert photo_channel(grey, GREY) is grey
    assert np.array_equal(photo_channel(grey[:, :, None], GREY), grey)
    assert not needs_colour(GREY) and needs_colour(RED_CHROMATICITY)


def test_shading_and_a_cast_shadow_change_grey_a_lot_and_the_chromaticity_little(crop):
    # The crop exposed twice as long (it is dark: mean ≈ 43 of 255), so that the band's pixels keep
    # more than a few 8-bit levels: in a deep shadow of a dark photo the ratio is quantisation noise.
    image, mask = crop
    image = np.clip(image.astype(np.float32) * 2.0, 0, 255).astype(np.uint8)
    shaded = np.clip(image * _shading(image.shape[:2])[:, :, None], 0, 255).astype(np.uint8)
    bark = mask > 0
    change = {}
    for channel in CHANNELS:
        before, after = (photo_channel(i, channel, mask).astype(np.float32)[bark] for i in (image, shaded))
        change[channel] = (float(np.abs(before - after).mean()), float(np.corrcoef(before, after)[0, 1]))
    (grey_change, grey_corr), (chroma_change, chroma_corr) = change[GREY], change[RED_CHROMATICITY]
    assert grey_change > 25 and grey_change > 4 * chroma_change, change
    assert chroma_corr > 0.93 and grey_corr < 0.9, change


def test_the_stretch_reads_the_bark_only_when_a_mask_is_given(crop):
    image, mask = crop
    repainted = image.copy()
    repainted[mask == 0] = (40, 200, 40)  # a green surround instead of the black one
    bark = mask > 0
    with_mask = [photo_channel(i, RED_CHROMATICITY, mask)[bark] for i in (image, repainted)]
    assert np.array_equal(*with_mask)
    assert not np.array_equal(*(photo_channel(i, RED_CHROMATICITY)[bark] for i in (image, repainted)))


def test_a_grey_photo_has_no_chromaticity(crop):
    image, _ = crop
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    decoded = cv2.imdecode(cv2.imencode(".jpg", grey)[1], cv2.IMREAD_COLOR)  # a grey JPEG read in colour
    assert decoded.shape == image.shape and not has_colour(decoded) and has_colour(image)
    for photo in (grey, grey[:, :, None], decoded):
        with pytest.raises(PhotoWithoutColour, match="no colour"):
            photo_channel(photo, RED_CHROMATICITY)
    assert issubclass(PhotoWithoutColour, ImageError)


def test_an_unknown_channel_or_a_float_image_is_refused(crop):
    image, _ = crop
    with pytest.raises(ValueError, match="unknown channel"):
        photo_channel(image, "blue")
    with pytest.raises(ValueError, match="uint8"):
        photo_channel(image.astype(np.float32), RED_CHROMATICITY)
