"""`benchmarks/vote_cost_plot.py`: a configuration is one point only where both runs measured it."""

from __future__ import annotations

import json

from benchmarks.vote_cost_plot import points


def test_a_point_pairs_recall_and_time_of_the_same_lists_probes_cap_and_quantizer(tmp_path):
    recall = {"rows": [
        {"descriptor": "rootsift", "nlist": 5128, "nprobe": 16, "query_descriptors": "all", "quantizer": "flat",
         "recall200": 0.871, "harsh200": 0.775},
        {"descriptor": "rootsift", "nlist": 32768, "nprobe": 16, "query_descriptors": 300, "quantizer": "hnsw",
         "recall200": 0.871, "harsh200": 0.775},
        {"descriptor": "rootsift", "nlist": 32768, "nprobe": 8, "query_descriptors": "all", "quantizer": "hnsw",
         "recall200": 0.842, "harsh200": 0.733}]}
    cost = {"rows": [
        {"nlist": 5125, "sweep": [{"nprobe": 16, "query_descriptors": "all", "quantizer": "flat",
                                   "p50_ms": 1012.0, "p95_ms": 1361.0}]},
        {"nlist": 32768, "sweep": [{"nprobe": 16, "query_descriptors": 300, "quantizer": "hnsw",
                                    "p50_ms": 125.0, "p95_ms": 137.0},
                                   {"nprobe": 16, "query_descriptors": 300, "quantizer": "flat",
                                    "p50_ms": 327.0, "p95_ms": 536.0}]}]}
    (tmp_path / "recall.json").write_text(json.dumps(recall))
    (tmp_path / "cost.json").write_text(json.dumps(cost))
    found = points(tmp_path / "recall.json", tmp_path / "cost.json")
    assert [(p["lists"], p["nprobe"], p["query_descriptors"], p["recall200"], p["p50_ms"]) for p in found] == [
        (5125, 16, "all", 0.871, 1012.0), (32768, 16, 300, 0.871, 125.0)]
