"""The similarity check after GV: the matches one rotation-scale-translation explains."""

import numpy as np
import pytest

from indexer.core.matching import (
    batched_geometric_verification,
    keypoint_extent,
    similarity_check,
    spatial_neighbours,
    unique_pairs,
)


def _keypoints(xy: np.ndarray) -> np.ndarray:
    return np.column_stack([xy, np.full(len(xy), 4.0), np.zeros(len(xy))]).astype(np.float32)


def _similar(xy: np.ndarray, degrees: float = 20.0, scale: float = 1.3, shift=(40.0, -25.0)) -> np.ndarray:
    a = np.deg2rad(degrees)
    rotation = scale * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return xy @ rotation.T + np.asarray(shift)


@pytest.fixture
def photos():
    """200 query keypoints in a 600 px square, their images under one similarity (+0.5 px
    noise) as the database photo; matches 0–59 are true, 60–199 point at random keypoints."""
    rng = np.random.default_rng(3)
    xy_q = rng.uniform(0, 600, (200, 2))
    xy_db = _similar(xy_q) + rng.normal(0, 0.5, xy_q.shape)
    wrong = rng.permutation(np.arange(60, 200))
    partner = np.concatenate([np.arange(60), wrong])
    putative = np.column_stack([np.arange(200), partner])
    return _keypoints(xy_q), _keypoints(xy_db), putative


def test_true_matches_gv_dropped_are_counted_again_and_chance_matches_are_not(photos):
    kp_q, kp_db, putative = photos
    verified = putative[:12]  # GV kept only a few of the true matches
    kept = similarity_check(kp_q, kp_db, verified, putative, tolerance=0.01)
    kept_true = kept.pairs[kept.pairs[:, 0] < 60]
    assert len(kept_true) == 60
    # a chance match lands within 1 % of the extent (≈ 8 px) of the transform rarely
    assert len(kept.pairs) - len(kept_true) <= 2


def test_verified_chance_matches_that_no_transform_explains_score_little(photos):
    kp_q, kp_db, putative = photos
    chance = putative[60:]
    kept = similarity_check(kp_q, kp_db, chance[:20], chance, tolerance=0.01)
    assert len(kept.pairs) <= 4


def test_the_tolerance_is_relative_to_the_database_keypoints_extent(photos):
    kp_q, kp_db, putative = photos
    verified = putative[:12]
    base = similarity_check(kp_q, kp_db, verified, putative, tolerance=0.01)
    # the same scene photographed at twice the resolution keeps the same matches
    scaled_db = kp_db.copy()
    scaled_db[:, :2] *= 2.0
    assert np.array_equal(similarity_check(kp_q, scaled_db, verified, putative, tolerance=0.01).pairs, base.pairs)
    assert keypoint_extent(scaled_db) == pytest.approx(2 * keypoint_extent(kp_db))


def test_one_pair_of_signatures_always_gets_the_same_answer(photos):
    kp_q, kp_db, putative = photos
    mixed = np.concatenate([putative[:8], putative[60:90]])
    first = similarity_check(kp_q, kp_db, mixed, putative, tolerance=0.02)
    for _ in range(5):
        assert np.array_equal(similarity_check(kp_q, kp_db, mixed, putative, tolerance=0.02).pairs, first.pairs)


def test_fewer_than_two_verified_matches_keep_nothing(photos):
    kp_q, kp_db, putative = photos
    assert similarity_check(kp_q, kp_db, putative[:1], putative, tolerance=0.02).score == 0
    assert similarity_check(kp_q, kp_db, np.zeros((0, 2), int), putative, tolerance=0.02).score == 0


@pytest.mark.parametrize("tolerance", [0.0, -0.1, float("nan"), float("inf")])
def test_a_tolerance_that_is_not_a_positive_number_is_refused(photos, tolerance):
    kp_q, kp_db, putative = photos
    with pytest.raises(ValueError, match="tolerance"):
        similarity_check(kp_q, kp_db, putative[:5], putative, tolerance)


def test_pairs_outside_the_images_are_refused(photos):
    kp_q, kp_db, putative = photos
    with pytest.raises(ValueError, match="outside"):
        similarity_check(kp_q, kp_db, putative[:5], np.array([[0, 999]]), 0.02)


def test_batched_gv_hands_back_the_mutual_pairs_it_verified_from():
    rng = np.random.default_rng(5)
    desc_q = rng.standard_normal((80, 16)).astype(np.float32)
    xy = rng.uniform(0, 300, (80, 2))
    kp_q = _keypoints(xy)
    databases, noisy = [], []
    for noise in (0.05, 0.05):
        d = desc_q + rng.normal(0, noise, desc_q.shape).astype(np.float32)
        noisy.append(d)
        databases.append((d, spatial_neighbours(_keypoints(_similar(xy)), 10)))
    putative: list[np.ndarray] = []
    accepted = batched_geometric_verification(kp_q, desc_q, spatial_neighbours(kp_q, 10), databases, 10, 0.2,
                                              putative=putative)
    assert len(putative) == len(databases)
    for pairs, mutual in zip(accepted, putative):
        assert len(mutual) == 80  # every descriptor's nearest neighbour is its own noisy copy
        assert set(map(tuple, pairs.tolist())) <= set(map(tuple, mutual.tolist()))


def test_unique_pairs_are_numpys_distinct_rows_in_its_order():
    rng = np.random.default_rng(3)
    pairs = np.column_stack([rng.integers(0, 40, 500), rng.integers(0, 37, 500)])
    got = unique_pairs(pairs, 37)
    np.testing.assert_array_equal(got, np.unique(pairs, axis=0))
    assert got.dtype == np.int32
    assert unique_pairs(np.zeros((0, 2), np.int32), 0).shape == (0, 2)


def _oblique(xy: np.ndarray) -> np.ndarray:
    """A plane seen by a camera turned 50° about the vertical axis: a homography that no
    similarity fits (the x axis foreshortened, more so on the far side)."""
    h = np.array([[0.64, 0.0, 40.0], [0.0, 1.0, -25.0], [-0.0002, 0.0, 1.0]])
    p = np.column_stack([xy, np.ones(len(xy))]) @ h.T
    return p[:, :2] / p[:, 2:]


@pytest.mark.parametrize("model", ["affine", "homography"])
def test_an_oblique_view_keeps_more_true_matches_with_a_richer_model(model):
    rng = np.random.default_rng(5)
    xy_q = rng.uniform(0, 600, (200, 2))
    kp_q, kp_db = _keypoints(xy_q), _keypoints(_oblique(xy_q) + rng.normal(0, 0.5, xy_q.shape))
    putative = np.column_stack([np.arange(200), np.concatenate([np.arange(60), rng.permutation(np.arange(60, 200))])])
    verified = putative[:20]
    plain = similarity_check(kp_q, kp_db, verified, putative, tolerance=0.01)
    richer = similarity_check(kp_q, kp_db, verified, putative, tolerance=0.01, model=model)
    true_kept = int((richer.pairs[:, 0] < 60).sum())
    assert true_kept > int((plain.pairs[:, 0] < 60).sum())
    assert true_kept >= (30 if model == "affine" else 58)  # of 60; the similarity keeps 8
    assert len(richer.pairs) - true_kept <= 3  # chance matches still rarely fit


def test_an_unknown_model_is_refused(photos):
    kp_q, kp_db, putative = photos
    with pytest.raises(ValueError, match="model must be one of"):
        similarity_check(kp_q, kp_db, putative[:12], putative, tolerance=0.01, model="projective")
