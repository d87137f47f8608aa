"""`benchmarks/field_photos.py`'s extra enrolled rows: a copy of an enrolled photo is detected by
the service at the asked multiple of the photo's own detection scale, or not sent at all."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.field_photos import scaled_copy
from indexer.core.imageio import decode_image, encode_jpeg
from indexer.core.keypoints import working_factor
from indexer.core.signatures import SIGNATURE_PRESETS

CONF = SIGNATURE_PRESETS["sift"]


def detected_width(width: int, height: int) -> float:
    return width / working_factor(width, height, CONF.phi, CONF.max_side)


@pytest.mark.parametrize("factor", [0.5, 2.0])
def test_a_scaled_copy_is_detected_at_the_factor_times_the_photo_scale(factor):
    photo = encode_jpeg(np.random.default_rng(0).integers(0, 255, (225, 758, 3), dtype=np.uint8), 92)
    copy = decode_image(scaled_copy(photo, factor))
    ratio = detected_width(copy.shape[1], copy.shape[0]) / detected_width(758, 225)
    assert ratio == pytest.approx(factor, rel=0.01)


def test_a_finer_copy_the_working_size_would_bring_back_down_is_not_made():
    phone = encode_jpeg(np.zeros((720, 2424, 3), np.uint8), 92)  # detected at the 1,600 px working size
    assert scaled_copy(phone, 2.0) is None and scaled_copy(phone, 0.5) is not None
