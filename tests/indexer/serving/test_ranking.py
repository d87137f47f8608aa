"""`indexer.serving.ranking`: a surface scores the mean of its best two photos, a tree its best
surface, and the best surfaces verified on too few photos are named for completion."""

from __future__ import annotations

import numpy as np

from indexer.core.signatures import Signature
from indexer.serving.candidates import CandidateSignature
from indexer.serving.ranking import VerifiedPhoto, rank_trees, surface_score, surfaces_to_complete

QUERY = Signature(np.c_[np.arange(20, dtype=np.float32)[:, None].repeat(2, 1), np.full((20, 2), 4.0)]
                  .astype(np.float32), np.zeros((20, 128), np.float32), None, "toy")


def photo(image_id: int, surface_id: int, tree_id: int, score: int, similarity: float = 0.1) -> VerifiedPhoto:
    keypoints = np.c_[np.arange(20, dtype=np.float32)[:, None].repeat(2, 1) + 100, np.full((20, 2), 4.0)]
    enrolled = CandidateSignature(image_id, surface_id, f"s{surface_id}", tree_id, f"tree-{tree_id}",
                                  keypoints.astype(np.float32), np.zeros((20, 128), np.uint8), None)
    pairs = np.c_[np.arange(min(score, 20)), np.arange(min(score, 20))].astype(np.int32)
    return VerifiedPhoto(enrolled, pairs, score, similarity)


def test_a_surface_scores_the_mean_of_its_best_two_photos_and_one_photo_its_own():
    assert surface_score([2, 30, 20]) == 25.0
    assert surface_score([30]) == 30.0
    assert surface_score([2, 30, 20], surface_photos=1) == 30.0


def test_a_surface_matched_twice_outranks_one_lucky_photo():
    photos = [photo(1, 1, 1, 19), photo(2, 1, 1, 17),  # tree 1: one surface, two photos agree
              photo(3, 2, 2, 22), photo(4, 2, 2, 3)]  # tree 2: one photo by chance
    ranked = rank_trees(QUERY, photos, top_k=2)
    assert [c.tree_id for c in ranked] == [1, 2]
    assert [c.score for c in ranked] == [18.0, 12.5]
    assert (ranked[0].image_id, ranked[0].image_score, len(ranked[0].matches)) == (1, 19, 19)
    assert [c.rank for c in ranked] == [1, 2]


def test_a_tree_scores_its_best_surface_not_the_mean_over_its_surfaces():
    photos = [photo(1, 1, 1, 40), photo(2, 1, 1, 36), photo(3, 2, 1, 4), photo(4, 2, 1, 2)]
    [only] = rank_trees(QUERY, photos, top_k=5)
    assert (only.tree_id, only.surface_id, only.score, only.image_id) == (1, 1, 38.0, 1)
    assert only.to_dict(include_matches=False)["score"] == 38.0
    assert only.to_dict(include_matches=False)["image_score"] == 40


def test_ties_fall_to_the_best_photo_then_its_bow_similarity():
    photos = [photo(1, 1, 1, 20, 0.1), photo(2, 1, 1, 10, 0.1),  # mean 15, best photo 20
              photo(3, 2, 2, 16, 0.1), photo(4, 2, 2, 14, 0.1),  # mean 15, best photo 16
              photo(5, 3, 3, 20, 0.5), photo(6, 3, 3, 10, 0.1)]  # mean 15, best 20, more similar
    assert [c.tree_id for c in rank_trees(QUERY, photos, top_k=3)] == [3, 1, 2]


def test_only_the_best_surfaces_with_fewer_than_two_verified_photos_are_completed():
    photos = [photo(1, 1, 1, 50),  # best surface, one photo verified: complete it
              photo(2, 2, 2, 40), photo(3, 2, 2, 30),  # two photos verified already
              photo(4, 3, 3, 20),  # third best, one photo
              photo(5, 4, 4, 5)]  # fourth: beyond the count asked for
    assert surfaces_to_complete(photos, count=3) == [1, 3]
    assert surfaces_to_complete(photos, count=1) == [1]
    assert surfaces_to_complete([], count=3) == []


def test_pairs_of_two_query_photos_count_as_photos_of_their_surface_with_matches_in_their_own_photo():
    from dataclasses import replace

    second = Signature(QUERY.keypoints + 500, QUERY.descriptors, None, "toy")
    # the same enrolled photo verified by both query photos: two pairs of one surface
    photos = [photo(1, 1, 1, 18), replace(photo(1, 1, 1, 20), query=1), photo(3, 2, 2, 22), photo(4, 2, 2, 3)]
    ranked = rank_trees([QUERY, second], photos, top_k=2)
    assert [c.tree_id for c in ranked] == [1, 2]
    assert ranked[0].score == 19.0 and ranked[0].query_photo == 1
    assert ranked[0].matches[0, 0] >= 500  # the second photo's keypoints
    assert ranked[1].query_photo == 0 and ranked[1].matches[0, 0] < 500
    # the first photo alone: its one pair with the surface
    assert [c.score for c in rank_trees(QUERY, photos[:1] + photos[2:], top_k=2)] == [18.0, 12.5]
