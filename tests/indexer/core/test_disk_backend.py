"""The pretrained peers' backends in the one signature pipeline: DISK and ALIKED with their own
keypoints (the bark rule, the cap γ) and describing SIFT's keypoints; no service setting can
choose any of them."""

from __future__ import annotations

from dataclasses import replace
from typing import get_args

import numpy as np
import pytest

from indexer.core.signatures import (
    DESCRIPTORS,
    PEER_DESCRIPTORS,
    compute_signature,
    compute_signature_pair,
    make_backend,
    preset,
)
from tests.indexer.core.test_signatures import _photo_with_bark_mask


@pytest.fixture(scope="module")
def backends():
    return {name: make_backend(name) for name in ("sift", *PEER_DESCRIPTORS)}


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


@pytest.mark.parametrize("name", ["disk", "aliked"])
def test_own_keypoints_lie_on_bark_clear_of_its_edge_at_most_gamma(backends, bark_crop, name):
    crop, bark = bark_crop
    conf = replace(preset(name), max_keypoints=80)
    signature = compute_signature(crop, bark, backends[name], conf)
    assert 0 < len(signature) <= 80
    assert signature.descriptors.shape == (len(signature), 128)
    margin = conf.border + conf.size_margin * signature.keypoints[0, 2]
    slack = 1.5  # the rule reads the distance map at the nearest pixel of a sub-pixel keypoint (ALIKED's)
    assert signature.keypoints[:, 0].min() >= 106 + margin - slack
    assert signature.keypoints[:, 1].min() >= margin - slack and signature.keypoints[:, 1].max() <= 240 - margin + 0.5
    assert signature.descriptor_model == backends[name].model_id and backends[name].model_id.startswith(name)


@pytest.mark.parametrize("name", ["disk", "aliked"])
def test_a_peer_with_its_own_keypoints_refuses_to_describe_others(backends, bark_crop, name):
    with pytest.raises(ValueError, match="own keypoints"):
        backends[name].describe(bark_crop[0][:, :, 0], np.zeros((3, 4), np.float32))


@pytest.mark.parametrize("name", ["disk-sift", "aliked-sift"])
def test_a_peer_at_sift_keypoints_describes_exactly_sifts_keypoints_with_unit_vectors(backends, bark_crop, name):
    crop, bark = bark_crop
    sift = compute_signature(crop, bark, backends["sift"], preset("sift"))
    peer = compute_signature(crop, bark, backends[name], preset(name))
    assert len(sift) > 20
    np.testing.assert_array_equal(peer.keypoints, sift.keypoints)
    assert peer.descriptors.shape == (len(sift), 128)
    np.testing.assert_allclose(np.linalg.norm(peer.descriptors, axis=1), 1.0, atol=1e-4)
    assert peer.descriptor_model.endswith("@sift") and peer.descriptor_model != backends[name.split("-")[0]].model_id


def test_a_peer_at_sift_keypoints_can_be_the_companion_of_sift(backends, bark_crop):
    crop, bark = bark_crop
    primary, companion = compute_signature_pair(crop, bark, backends["sift"], backends["aliked-sift"], preset("sift"))
    alone = compute_signature(crop, bark, backends["aliked-sift"], preset("aliked-sift"))
    np.testing.assert_array_equal(companion.keypoints, primary.keypoints)
    np.testing.assert_allclose(companion.descriptors, alone.descriptors, atol=1e-5)
    with pytest.raises(ValueError, match="own keypoints"):
        compute_signature_pair(crop, bark, backends["sift"], backends["aliked"], preset("sift"))


def test_peers_are_evaluation_descriptors_that_no_service_setting_can_choose():
    from app.settings import Descriptor
    from indexer.pipeline.cli_common import DESCRIPTOR_CHOICES

    for name in PEER_DESCRIPTORS:
        assert name in DESCRIPTORS
        assert name not in get_args(Descriptor) and name not in DESCRIPTOR_CHOICES


def test_barkid_eval_help_names_every_peer_and_its_label():
    from indexer.pipeline.evaluation.args import build_parser
    from indexer.pipeline.evaluation.report import descriptor_label

    text = " ".join(build_parser("eval").format_help().split())
    for name in PEER_DESCRIPTORS:
        assert name in text
    assert descriptor_label("sift+aliked-sift") == "SIFT+ALIKED@SIFT"
    args = build_parser("eval").parse_args(["DATA", "--descriptor", "aliked,disk-sift"])
    assert args.descriptor == ("aliked", "disk-sift")
