"""`benchmarks/vote_search_cost.py`: the adds it times after a load are new photos of the index;
its sweep times every probe count, query-descriptor cap and quantizer of one index."""

from __future__ import annotations

import faiss
import numpy as np

from benchmarks.vote_search_cost import add_cost, exact_quantizer, sweep
from indexer.store.vote_index import VoteIndex


def test_timed_adds_are_new_photos_holding_the_given_descriptors():
    rng = np.random.default_rng(0)
    index = VoteIndex(16)
    index.add(7, rng.random((5, 16), np.float32))
    descriptors = [rng.random((3, 16), np.float32), rng.random((4, 16), np.float32)]
    costs = add_cost(index, descriptors, 3)
    assert len(costs) == 3 and all(c >= 0 for c in costs)
    assert index.image_ids() == {7, 8, 9, 10} and index.ntotal == 5 + 3 + 4 + 3
    assert index.search(descriptors[1], 1).ids.tolist() == [9]


def test_the_sweep_times_every_combination_and_leaves_the_index_as_served():
    """Probes × query-descriptor caps × quantizers (the HNSW graph, then the same centroids
    searched exactly), one row each; the index's own probes, cap and quantizer afterwards."""
    rng = np.random.default_rng(1)
    index = VoteIndex(16, flat_max=10, pq_m=4, nprobe=2, hnsw_lists=8)
    index.reset(8, rng.random((8 * 39, 16), np.float32))
    for image_id in range(1, 6):
        index.add(image_id, rng.random((20, 16), np.float32))
    queries = [rng.random((12, 16), np.float32), rng.random((9, 16), np.float32)]
    rows = sweep(index, queries, [2, 4], [None, 5], ["hnsw", "flat"])
    assert [(r["quantizer"], r["nprobe"], r["query_descriptors"]) for r in rows] == [
        (q, p, c) for q in ("hnsw", "flat") for p in (2, 4) for c in ("all", 5)]
    assert all(r["p95_ms"] >= r["p50_ms"] >= 0 for r in rows)
    ivf = faiss.extract_index_ivf(index._index)
    assert index.quantizer == "hnsw" and ivf.nprobe == 2 and index.query_descriptors is None
    np.testing.assert_array_equal(exact_quantizer(index).reconstruct_n(0, 8),
                                  faiss.downcast_index(ivf.quantizer).storage.reconstruct_n(0, 8))
