"""`benchmarks/vote_search_cost.py`: the adds it times after a load are new photos of the index."""

from __future__ import annotations

import numpy as np

from benchmarks.vote_search_cost import add_cost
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
