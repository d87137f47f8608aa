"""The PQ fast-scan kind (``pqfs``: FAISS ``PQ{m}x4fs,RFlat``) that large collections get: its
parameters on disk, its recall against exact search, the ID selector, removal, the checksum, and
older files of a collection that has grown past the threshold. Real FAISS files, real SQLite."""

from __future__ import annotations

import json

import numpy as np
import pytest

from indexer.store.blobs import encode_bow
from indexer.store.bow_index import BowIndex, IndexCorrupt, ensure_consistent, l2_normalise
from indexer.store.database import Store
from indexer.store.schema import ImageRecord, SignatureRecord
from tests.indexer.store.conftest import add_tree_surface

DIM = 64
THRESHOLD = 1000  # lowered from the service's default so that 2,000 vectors make a pqfs index


def clustered_bows(n: int, seed: int = 0, clusters: int = 40) -> np.ndarray:
    """(n, DIM) float32 non-negative sparse-ish vectors around `clusters` centres, l2-normalised
    (like TF-IDF BoWs of photos of a few surfaces)."""
    rng = np.random.default_rng(seed)
    centres = rng.random((clusters, DIM)) * (rng.random((clusters, DIM)) < 0.3)
    which = rng.integers(clusters, size=n)
    noise = rng.random((n, DIM)) * (rng.random((n, DIM)) < 0.3)
    return l2_normalise((centres[which] + 0.6 * noise + 1e-3).astype(np.float32))


def exact_top(bows: np.ndarray, ids: np.ndarray, query: np.ndarray, k: int) -> np.ndarray:
    return ids[np.argsort(-(bows @ l2_normalise(query)))[:k]]


@pytest.fixture(scope="module")
def pqfs_index() -> tuple[BowIndex, np.ndarray, np.ndarray]:
    bows = clustered_bows(2000)
    ids = np.arange(10, 2010)
    index = BowIndex(DIM, fast_threshold=THRESHOLD)
    index.rebuild(ids, bows, generation=3)
    return index, ids, bows


def test_collections_past_the_threshold_get_pqfs_with_m_of_two_dimensions(pqfs_index):
    index, _, _ = pqfs_index
    assert index.kind == "pqfs" and not index.needs_rebuild()
    assert index.parameters() == {"pq_m": 32, "pq_nbits": 4, "k_factor": 16}
    small = BowIndex(DIM, fast_threshold=THRESHOLD)
    small.rebuild(np.arange(999), clustered_bows(999))
    assert small.kind == "flat"


def test_pqfs_recall_against_flat_is_at_least_99_percent(pqfs_index):
    index, ids, bows = pqfs_index
    queries = clustered_bows(40, seed=1)
    recalls = []
    for query in queries:
        found = index.search(query, k=50)
        recalls.append(len(set(found.ids) & set(exact_top(bows, ids, query, 50))) / 50)
        # the similarities are exact cosines (re-scored on the stored float32 vectors)
        assert np.allclose(found.similarities, bows[found.ids - 10] @ l2_normalise(query), atol=1e-5)
    assert np.mean(recalls) >= 0.99


def test_pqfs_kind_and_parameters_survive_save_and_load(tmp_path):
    bows = clustered_bows(2000, seed=2)
    index = BowIndex(DIM, tmp_path / "bow.faiss", fast_threshold=THRESHOLD, k_factor=12)
    index.rebuild(np.arange(2000), bows, generation=9)
    index.tag = "sift|v1"
    index.save()
    meta = json.loads((tmp_path / "bow.faiss.json").read_text())
    assert (meta["kind"], meta["pq_m"], meta["pq_nbits"], meta["k_factor"], meta["fast_threshold"]) == \
        ("pqfs", 32, 4, 12, THRESHOLD)
    loaded = BowIndex.load(tmp_path / "bow.faiss", fast_threshold=THRESHOLD)  # k_factor comes from the sidecar
    assert (loaded.kind, loaded.parameters(), loaded.generation, loaded.tag) == \
        ("pqfs", {"pq_m": 32, "pq_nbits": 4, "k_factor": 12}, 9, "sift|v1")
    assert loaded.ids() == set(range(2000)) and not loaded.needs_rebuild()
    for query in bows[:5]:
        assert np.array_equal(loaded.search(query, k=20).ids, index.search(query, k=20).ids)


def test_damaged_pqfs_file_is_rejected_by_the_checksum(tmp_path):
    index = BowIndex(DIM, tmp_path / "bow.faiss", fast_threshold=THRESHOLD)
    index.rebuild(np.arange(2000), clustered_bows(2000, seed=3))
    index.save()
    data = bytearray((tmp_path / "bow.faiss").read_bytes())
    data[len(data) // 2] ^= 0x40
    (tmp_path / "bow.faiss").write_bytes(bytes(data))
    with pytest.raises(IndexCorrupt, match="checksum"):
        BowIndex.load(tmp_path / "bow.faiss", fast_threshold=THRESHOLD)
    (tmp_path / "bow.faiss").write_bytes(bytes(data[: len(data) // 3]))
    with pytest.raises(IndexCorrupt, match="checksum"):
        BowIndex.load(tmp_path / "bow.faiss", fast_threshold=THRESHOLD)


def test_pqfs_id_selector_filters_inside_the_search(pqfs_index):
    index, ids, bows = pqfs_index
    rng = np.random.default_rng(4)
    for n_allowed in (30, 600):
        allowed = rng.choice(ids, n_allowed, replace=False)
        query = bows[int(rng.integers(len(ids)))]
        found = index.search(query, k=200, allowed_ids=allowed)
        assert set(found.ids) <= set(allowed)
        assert len(found.ids) == min(200, n_allowed)
        best = exact_top(bows[allowed - 10], allowed, query, len(found.ids))
        assert len(set(found.ids) & set(best)) >= 0.99 * len(best)  # the best admissible ones
    assert len(index.search(bows[0], k=200, allowed_ids=[]).ids) == 0


def test_pqfs_remove_and_replace_keep_the_kind_and_the_other_vectors():
    bows = clustered_bows(2100, seed=5)
    index = BowIndex(DIM, fast_threshold=THRESHOLD)
    index.rebuild(np.arange(2000), bows[:2000])
    assert index.remove([5, 6, 99_999]) == 2
    assert index.remove([99_999]) == 0
    assert index.kind == "pqfs" and index.ntotal == 1998 and {5, 6} & index.ids() == set()
    assert 5 not in index.search(bows[5], k=10).ids
    assert index.search(bows[7], k=1).ids[0] == 7
    index.add([7], bows[2050:2051])  # replaces id 7
    assert index.ntotal == 1998 and index.search(bows[2050], k=1).ids[0] == 7
    index.add([3000], bows[2060:2061])
    assert index.ntotal == 1999 and index.search(bows[2060], k=1).ids[0] == 3000
    index.remove(np.arange(1600))
    assert index.needs_rebuild()  # below half the threshold: exact search again
    remaining = sorted(index.ids())
    assert remaining == list(range(1600, 2000)) + [3000]
    index.rebuild(np.array(remaining), np.vstack([bows[1600:2000], bows[2060:2061]]))
    assert index.kind == "flat"


def test_removing_ids_the_index_does_not_hold_changes_nothing_and_counts_only_those_held():
    bows = clustered_bows(1200, seed=3)
    ids = np.arange(1, 1201)
    index = BowIndex(DIM, fast_threshold=THRESHOLD)
    index.rebuild(ids, bows)
    before = index.search(bows[5], 20)
    assert index.remove([5000, 5001]) == 0  # what a catch-up asks for each photo it adds
    assert index.ntotal == 1200 and index.ids() == set(ids.tolist())
    after = index.search(bows[5], 20)
    assert after.ids.tolist() == before.ids.tolist()
    assert index.remove([5000, 7, 8]) == 2 and index.ntotal == 1198 and not index.ids() & {7, 8}


def test_pqfs_after_removals_and_adds_finds_the_added_vectors_and_keeps_recall():
    bows = clustered_bows(2300, seed=7)
    index = BowIndex(DIM, fast_threshold=THRESHOLD)
    index.rebuild(np.arange(2000), bows[:2000])
    content = {i: bows[i] for i in range(2000)}
    rng = np.random.default_rng(8)
    for step in range(4):  # removals that leave the last block of 32 partly filled, then adds
        drop = rng.choice(sorted(content), 37 + step, replace=False)
        assert index.remove(drop) == len(drop)
        for i in drop:
            del content[int(i)]
        added = np.arange(5000 + 10 * step, 5000 + 10 * step + 3)
        index.add(added, bows[2000 + 3 * step: 2003 + 3 * step])
        content.update({int(i): bows[2000 + 3 * step + j] for j, i in enumerate(added)})
    ids = np.array(sorted(content))
    vectors = np.stack([content[int(i)] for i in ids])
    assert index.ids() == set(ids.tolist()) and index.ntotal == len(ids)
    for query in clustered_bows(20, seed=9):
        found = index.search(query, k=30)
        assert len(set(found.ids) & set(exact_top(vectors, ids, query, 30))) >= 29
    for i in (5000, 5011, 5032):
        assert index.search(content[i], k=1).ids[0] == i


# ------------------------------------------------------------------------------ against the database


@pytest.fixture
def store_with_700_bows(database_url, tmp_path):
    """A real store holding 700 images with BoW signatures (generation 1)."""
    store = Store(database_url, tmp_path)
    bows = clustered_bows(700, seed=6)
    with store.session() as session:
        _, surface = add_tree_surface(session, "EL-tree-1", "EL-tree-1_frame-1")
        images = [ImageRecord(surface_id=surface.id, sha256=f"{i:064x}", width=1, height=1, bytes=1)
                  for i in range(len(bows))]
        session.add_all(images)
        session.flush()
        session.add_all([SignatureRecord(image_id=image.id, descriptor_model="m", vocabulary_version="v", n=0,
                                         keypoints=b"", descriptor_rows=0, descriptor_cols=128,
                                         descriptor_dtype="uint8", descriptors=b"", bow=encode_bow(bow))
                         for image, bow in zip(images, bows)])
        store.bump_index_generation(session)
    yield store
    store.dispose()


def test_older_flat_file_loads_and_becomes_pqfs_once_past_the_threshold(store_with_700_bows):
    store = store_with_700_bows

    def check(fast_threshold: int):
        return ensure_consistent(store, DIM, descriptor_model="m", vocabulary_version="v",
                                 fast_threshold=fast_threshold)

    index, _ = check(10_000)
    assert index.kind == "flat"
    sidecar = store.index_path.with_name(store.index_path.name + ".json")
    meta = json.loads(sidecar.read_text())
    del meta["fast_threshold"]  # a sidecar as written before the pqfs kind existed
    sidecar.write_text(json.dumps(meta))
    older = BowIndex.load(store.index_path, fast_threshold=500)
    assert (older.kind, older.ntotal) == ("flat", 700) and older.needs_rebuild()
    index, consistency = check(500)
    assert consistency.rebuilt and "kind flat" in consistency.reason
    assert index.kind == "pqfs" and index.ntotal == 700
    again, consistency = check(500)
    assert not consistency.rebuilt and again.kind == "pqfs" and again.parameters() == index.parameters()
