"""The DISK backend in the one signature pipeline: its own keypoints, the bark rule, the cap γ; and
no service setting can choose it."""

from __future__ import annotations

from dataclasses import replace
from typing import get_args

import numpy as np
import pytest

from indexer.core.signatures import DESCRIPTORS, compute_signature, make_backend, preset
from tests.indexer.core.test_signatures import _photo_with_bark_mask


@pytest.fixture(scope="module")
def disk():
    return make_backend("disk")


@pytest.fixture(scope="module")
def bark_crop(synth_small):
    """A 320 × 240 piece of a frame photo's bark, with its left third marked non-bark."""
    image, mask, _ = _photo_with_bark_mask(synth_small)
    ys, xs = np.nonzero(mask)
    cy, cx = int(ys.mean()), int(xs.mean())
    crop = np.ascontiguousarray(image[cy - 120:cy + 120, cx - 160:cx + 160])
    bark = np.full(crop.shape[:2], 255, np.uint8)
    bark[:, :106] = 0
    return crop, bark


def test_disk_keypoints_lie_on_bark_clear_of_its_edge_at_most_gamma(disk, bark_crop):
    crop, bark = bark_crop
    conf = replace(preset("disk"), max_keypoints=80)
    signature = compute_signature(crop, bark, disk, conf)
    assert 0 < len(signature) <= 80
    assert signature.descriptors.shape == (len(signature), 128)
    margin = conf.border + conf.size_margin * signature.keypoints[0, 2]
    assert signature.keypoints[:, 0].min() >= 106 + margin - 1
    assert signature.keypoints[:, 1].min() >= margin - 1 and signature.keypoints[:, 1].max() <= 240 - margin
    assert signature.descriptor_model == disk.model_id and disk.model_id.startswith("disk:")


def test_disk_describes_only_its_own_keypoints(disk, bark_crop):
    with pytest.raises(ValueError, match="own keypoints"):
        disk.describe(bark_crop[0][:, :, 0], np.zeros((3, 4), np.float32))


def test_disk_is_an_evaluation_descriptor_that_no_service_setting_can_choose():
    from app.settings import Descriptor
    from indexer.pipeline.cli_common import DESCRIPTOR_CHOICES

    assert "disk" in DESCRIPTORS
    assert "disk" not in get_args(Descriptor) and "disk" not in DESCRIPTOR_CHOICES
