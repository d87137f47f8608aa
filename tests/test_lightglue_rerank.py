"""`benchmarks/lightglue_rerank.py`: the wheel's LightGlue loads offline and finds a photo in
itself, and a rerank moves each query's top k above the rest in LightGlue's order."""

from __future__ import annotations

import numpy as np

from benchmarks.lightglue_rerank import lightglue_matches, load_lightglue, rerank
from indexer.core.signatures import Signature


def test_a_rerank_orders_the_top_k_by_match_count_above_the_rest_in_gv_order():
    gv = np.array([[np.nan, 50.0, 40.0, 30.0, 20.0]])
    order = np.array([[1, 2, 3]])  # GV's top 3, best first
    counts = np.array([[5.0, 90.0, 5.0]])
    scores = rerank(gv, order, counts, k=2)
    ranked = list(np.argsort(-np.nan_to_num(scores, nan=-np.inf), kind="stable")[0])
    assert ranked[:4] == [2, 1, 3, 4]  # columns 1, 2 by LightGlue's count; 3, 4 keep GV's order
    assert np.isnan(scores[0, 0])
    tie = rerank(gv, order, np.array([[7.0, 7.0, 0.0]]), k=2)
    assert tie[0, 1] > tie[0, 2]  # equal counts: GV breaks the tie


def test_the_wheels_lightglue_matches_a_photo_with_itself_far_more_than_with_another():
    model = load_lightglue("aliked")

    def signature(seed: int) -> Signature:
        r = np.random.default_rng(seed)
        kp = np.zeros((200, 4), np.float32)
        kp[:, :2] = r.uniform(10, 300, (200, 2))
        d = r.normal(size=(200, 128)).astype(np.float32)
        return Signature(kp, d / np.linalg.norm(d, axis=1, keepdims=True), None, "test")

    a, b = signature(1), signature(2)
    same = lightglue_matches(model, a, a, (320, 320), (320, 320))
    other = lightglue_matches(model, a, b, (320, 320), (320, 320))
    assert same >= 150 and other < same / 4
