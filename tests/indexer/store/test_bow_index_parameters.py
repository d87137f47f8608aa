"""The index sidecar records the search parameters of the kind chosen by size. Real FAISS files."""

from __future__ import annotations

import json

import numpy as np

from indexer.store.bow_index import BowIndex, l2_normalise

DIM = 32


def bows(n: int) -> np.ndarray:
    rng = np.random.default_rng(5)
    return l2_normalise(rng.random((n, DIM)).astype(np.float32) * (rng.random((n, DIM)) < 0.3) + 1e-3)


def test_ivf_sidecar_records_nlist_and_nprobe_and_flat_records_none(tmp_path):
    ivf = BowIndex(DIM, tmp_path / "ivf.faiss", ivf_threshold=400, nprobe=7)
    ivf.rebuild(np.arange(900), bows(900))
    ivf.save()
    meta = json.loads((tmp_path / "ivf.faiss.json").read_text())
    assert (meta["kind"], meta["nlist"], meta["nprobe"]) == ("ivf", 30, 7)
    assert BowIndex.load(tmp_path / "ivf.faiss", nprobe=7).parameters() == {"nlist": 30, "nprobe": 7}

    flat = BowIndex(DIM, tmp_path / "flat.faiss", ivf_threshold=400)
    flat.rebuild(np.arange(300), bows(300))
    flat.save()
    meta = json.loads((tmp_path / "flat.faiss.json").read_text())
    assert meta["kind"] == "flat" and "nlist" not in meta and "nprobe" not in meta
