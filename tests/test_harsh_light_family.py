"""The parts of `benchmarks/harsh_light_family.py` its figures rest on: the detector choices, the
share of shadow in a keypoint's disk, the pose pairs, and the signature it measures, which must be
the service's own for the preset choice."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.harsh_light_family import BRIGHT, DARK, disk_shares, parse_choice, pose_pair, signature_of, tree_of
from indexer.core.signatures import compute_signature, make_backend, preset


class _Posed:
    def __init__(self, pose: str):
        self.pose = pose


def _bark(seed: int = 3) -> np.ndarray:
    """A textured grey photo (240, 320) u8 with blobs SIFT finds at σ = 3."""
    import cv2

    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.normal(0, 1, (240, 320)).astype(np.float32), (0, 0), 4)
    return np.clip(128 + 60 * noise / noise.std(), 20, 230).astype(np.uint8)


def test_choice_spec_names_normalisation_threshold_sigma_and_shadow_filter():
    assert parse_choice("none") == {"normalise": "none", "contrast_threshold": None, "shadow": None, "sigma": None}
    assert parse_choice("clahe:2:8,contrast=0.012,shadow=0.3,sigma=5") == {
        "normalise": "clahe:2:8", "contrast_threshold": 0.012, "shadow": 0.3, "sigma": 5.0}
    with pytest.raises(ValueError):
        parse_choice("sharpen")


def test_disk_share_is_the_flagged_fraction_around_each_keypoint():
    flags = np.zeros((100, 100), bool)
    flags[:, :50] = True
    keypoints = np.array([[20, 50, 10, 0], [80, 50, 10, 0], [50, 50, 10, 0]], np.float32)
    shares = disk_shares(flags, keypoints)
    assert shares[0] == 1.0 and shares[1] == 0.0
    assert 0.4 < shares[2] < 0.6


def test_pose_pairs_are_front_front_front_side_and_left_right():
    front, left, right = _Posed("front"), _Posed("left"), _Posed("right")
    assert pose_pair(front, front) == "front-front"
    assert pose_pair(front, left) == pose_pair(right, front) == "front-side"
    assert pose_pair(left, right) == "left-right"
    assert pose_pair(left, left) is None
    assert tree_of("EL-tree-10_frame-2") == "EL-tree-10"


def test_preset_choice_gives_the_services_signature_bit_for_bit():
    image, backend = _bark(), make_backend("sift")
    served = compute_signature(image, None, backend, preset("sift"))
    measured = signature_of(image, None, parse_choice(preset("sift").normalise), backend)
    assert len(served) > 20
    np.testing.assert_array_equal(served.keypoints, measured.keypoints)
    np.testing.assert_array_equal(served.descriptors, measured.descriptors)


def test_shadow_filter_keeps_no_keypoint_whose_disk_is_mostly_black_or_white():
    image = _bark()
    image[:, :110] = np.where(image[:, :110] < 128, 0, image[:, :110])  # shadowed texture: black holes
    image[:, 220:] = np.where(image[:, 220:] > 128, 255, image[:, 220:])  # saturated highlights
    backend = make_backend("sift")
    plain = signature_of(image, None, parse_choice("none"), backend)
    filtered = signature_of(image, None, parse_choice("none,shadow=0.3"), backend)
    extreme = (image <= DARK) | (image >= BRIGHT)
    assert (disk_shares(extreme, plain.keypoints) > 0.3).any()
    assert len(filtered) > 0
    assert (disk_shares(extreme, filtered.keypoints) <= 0.3).all()
