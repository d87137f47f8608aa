"""What the tests of the pretrained peers (DISK, ALIKED) check alike: a bark-like texture to run
them on, their keypoints' order and unit descriptors, and given points described as the
network's own keypoints."""

from __future__ import annotations

import numpy as np


def texture(seed: int = 0, size: int = 160) -> np.ndarray:
    """(size, size) uint8 grey: 8 × 8 px blocks of random brightness with pixel noise."""
    rng = np.random.default_rng(seed)
    coarse = rng.random((size // 8, size // 8))
    return np.clip(np.kron(coarse, np.ones((8, 8))) * 200 + rng.normal(0, 10, (size, size)) + 20, 0, 255).astype(np.uint8)


def checked_keypoints(features, grey: np.ndarray, max_keypoints: int) -> np.ndarray:
    """The peer's keypoints of `grey` (N, 2), checked: at most `max_keypoints`, strongest first,
    one unit 128-d descriptor each."""
    xy, scores, descriptors = features(grey, max_keypoints=max_keypoints)
    assert 0 < len(xy) <= max_keypoints
    assert xy.shape == (len(xy), 2) and descriptors.shape == (len(xy), 128)
    assert np.all(np.diff(scores) <= 0)
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=1), 1.0, atol=1e-4)
    return xy


def check_describes_own_keypoints(features, grey: np.ndarray, max_keypoints: int = 50) -> None:
    """`describe_at` the peer's own keypoints gives the descriptors it gave them."""
    xy, _, own = features(grey, max_keypoints=max_keypoints)
    at = features.describe_at(grey, xy)
    assert at.shape == own.shape
    np.testing.assert_allclose(np.sum(at * own, axis=1), 1.0, atol=1e-3)
