"""`benchmarks/vote_recall.py`'s counting: a tree's rank among the voted photos, both descriptors'
votes fused on one scale, recall per light."""

from __future__ import annotations

import numpy as np

from benchmarks.vote_recall import MISSING, build, fused, quantizer_of, row, set_nprobe, tree_rank
from indexer.store.vote_index import TRAIN_PER_LIST

TREES = {1: "a", 2: "b", 3: "c", 4: "b"}


def test_a_trees_rank_is_its_best_voted_photos_position():
    ids, weights = np.array([3, 1, 2, 4]), np.array([0.5, 2.0, 1.0, 3.0])
    assert tree_rank(ids, weights, "b", TREES) == 0  # photo 4 leads
    assert tree_rank(ids, weights, "a", TREES) == 1
    assert tree_rank(ids, weights, "c", TREES) == 3


def test_a_tree_without_votes_is_missing():
    assert tree_rank(np.array([1]), np.array([1.0]), "c", TREES) == MISSING
    assert tree_rank(np.zeros(0, np.int64), np.zeros(0), "a", TREES) == MISSING


def test_fused_votes_scale_each_descriptor_by_its_best_photo():
    ids, total = fused((np.array([1, 2]), np.array([2.0, 1.0])), (np.array([2, 3]), np.array([4.0, 2.0])))
    assert ids.tolist() == [1, 2, 3]
    assert np.allclose(total, [1.0, 0.5 + 1.0, 0.5])


def test_fusing_with_no_votes_keeps_the_other_descriptors():
    ids, total = fused((np.array([5]), np.array([3.0])), (np.zeros(0, np.int64), np.zeros(0)))
    assert ids.tolist() == [5] and np.allclose(total, [1.0])


def test_recall_counts_ranks_below_k_per_light():
    harsh = np.array([False, False, True, True])
    out = row([0, 150, 5, MISSING], harsh, descriptor="sift")
    assert out["recall1"] == 0.25 and out["recall200"] == 0.75
    assert out["standard200"] == 1.0 and out["harsh200"] == 0.5
    assert out["descriptor"] == "sift"


def test_a_lists_variant_is_the_served_ivfpq_trained_on_39_rows_a_list_holding_every_vector():
    rng = np.random.default_rng(0)
    vectors = rng.random((20 * TRAIN_PER_LIST, 128), np.float32)
    ids = np.arange(len(vectors), dtype=np.int64)
    index, size = build("l16", vectors, ids)
    set_nprobe(index, 4)
    assert size == 40 and index.ntotal == len(vectors) and quantizer_of(index) == "flat"
    assert index.nlist == 16 and index.nprobe == 4
    assert index.search(vectors[:1], 1)[1][0, 0] == 0
