"""The FAISS BoW index: exact and IVF kinds, ID-selector filtering inside the search, atomic saves,
and the consistency check that rebuilds it from the database. Real FAISS, real SQLite."""

from __future__ import annotations

import json

import numpy as np
import pytest

from indexer.store.blobs import encode_bow
from indexer.store.bow_index import BowIndex, ensure_consistent, l2_normalise, rebuild_from_database
from indexer.store.database import Store
from indexer.store.schema import ImageRecord, SignatureRecord
from tests.indexer.store.conftest import add_tree_surface

DIM = 64


def random_bows(n: int, seed: int = 0) -> np.ndarray:
    """(n, DIM) float32 sparse-ish non-negative vectors, l2-normalised (like TF-IDF BoWs)."""
    rng = np.random.default_rng(seed)
    bows = rng.random((n, DIM)).astype(np.float32) * (rng.random((n, DIM)) < 0.2)
    bows[:, 0] += 1e-3
    return l2_normalise(bows)


def test_flat_search_is_exact_cosine_ranking():
    bows = random_bows(300)
    ids = np.arange(1000, 1300)
    index = BowIndex(DIM, ivf_threshold=10_000)
    index.rebuild(ids, bows)
    assert index.kind == "flat"
    query = bows[17] + 0.05 * bows[40]
    found = index.search(query, k=10)
    expected = ids[np.argsort(-(bows @ l2_normalise(query)))[:10]]
    assert np.array_equal(found.ids, expected)
    assert found.ids[0] == 1017
    assert np.all(np.diff(found.similarities) <= 1e-6)


def test_large_collections_switch_to_ivf_with_sqrt_n_lists():
    bows = random_bows(900, seed=1)
    index = BowIndex(DIM, ivf_threshold=500, nprobe=30)
    index.rebuild(np.arange(900), bows)
    assert index.kind == "ivf"
    assert index._index.nlist == 30  # round(sqrt(900))
    found = index.search(bows[123], k=5)
    assert found.ids[0] == 123


@pytest.mark.parametrize("ivf_threshold", [10_000, 500])
def test_id_selector_filters_inside_the_search(ivf_threshold):
    bows = random_bows(1000, seed=2)
    ids = np.arange(1, 1001)
    index = BowIndex(DIM, ivf_threshold=ivf_threshold, nprobe=1000)  # nprobe = all lists: exact
    index.rebuild(ids, bows)
    rng = np.random.default_rng(3)
    for n_allowed in (50, 350):
        allowed = rng.choice(ids, n_allowed, replace=False)
        query = bows[int(rng.choice(ids)) - 1]
        found = index.search(query, k=200, allowed_ids=allowed)
        assert set(found.ids) <= set(allowed)
        assert len(found.ids) == min(200, n_allowed)
        # the best admissible ones, not a cut of the unfiltered top 200
        sims = bows[allowed - 1] @ query
        best = allowed[np.argsort(-sims)[:len(found.ids)]]
        assert set(found.ids) == set(best)
    assert len(index.search(bows[0], k=200, allowed_ids=[]).ids) == 0


def test_add_replace_remove():
    bows = random_bows(20, seed=4)
    index = BowIndex(DIM)
    index.add(np.arange(10), bows[:10])
    index.add([3], bows[15:16])  # replaces id 3
    assert index.ntotal == 10
    assert index.search(bows[15], k=1).ids[0] == 3
    assert index.remove([3, 4, 99]) == 2
    assert index.ids() == set(range(10)) - {3, 4}
    with pytest.raises(ValueError, match="dimension"):
        index.add([50], np.zeros((1, DIM + 1), np.float32))


@pytest.mark.parametrize("ivf_threshold", [10_000, 100])
def test_save_and_load_round_trip_atomically(tmp_path, ivf_threshold):
    bows = random_bows(200, seed=5)
    index = BowIndex(DIM, tmp_path / "bow.faiss", ivf_threshold=ivf_threshold)
    index.rebuild(np.arange(5, 205), bows, generation=7)
    index.tag = "sift|v1"
    index.save()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bow.faiss", "bow.faiss.json"]  # no temp files left
    loaded = BowIndex.load(tmp_path / "bow.faiss", ivf_threshold=ivf_threshold)
    assert (loaded.generation, loaded.tag, loaded.kind, loaded.ids()) == (7, "sift|v1", index.kind, set(range(5, 205)))
    assert np.array_equal(loaded.search(bows[10], k=5).ids, index.search(bows[10], k=5).ids)


# ------------------------------------------------------------------------------ against the database


@pytest.fixture
def store_with_bows(database_url, tmp_path):
    """A real store (SQLite file or PostgreSQL database) holding 40 images with BoW signatures;
    generation = 40."""
    store = Store(database_url, tmp_path)
    bows = random_bows(40, seed=6)
    with store.session() as session:
        _, surface = add_tree_surface(session, "EL-tree-1", "EL-tree-1_frame-1")
        for i, bow in enumerate(bows):
            image = ImageRecord(surface_id=surface.id, sha256=f"{i:064x}", width=1, height=1, bytes=1)
            session.add(image)
            session.flush()
            session.add(SignatureRecord(image_id=image.id, descriptor_model="m", vocabulary_version="v", n=0,
                                        keypoints=b"", descriptor_rows=0, descriptor_cols=128,
                                        descriptor_dtype="uint8", descriptors=b"", bow=encode_bow(bow)))
            store.bump_index_generation(session)
    yield store, bows
    store.dispose()


def check(store):
    return ensure_consistent(store, DIM, descriptor_model="m", vocabulary_version="v")


def test_missing_index_is_rebuilt_then_found_consistent(store_with_bows):
    store, bows = store_with_bows
    index, consistency = check(store)
    assert consistency.rebuilt and "missing" in consistency.reason
    assert index.ntotal == 40 and index.generation == 40 == store.index_generation()
    assert store.index_path.exists()
    again, consistency = check(store)
    assert not consistency.rebuilt and consistency.reason == "ok"
    assert again.ids() == index.ids()
    store.index_path.unlink()
    again, consistency = check(store)
    assert consistency.rebuilt and again.ntotal == 40


def test_generation_mismatch_triggers_rebuild(store_with_bows):
    store, bows = store_with_bows
    check(store)
    with store.session() as session:
        store.bump_index_generation(session)
    index, consistency = check(store)
    assert consistency.rebuilt and "generation" in consistency.reason
    assert index.generation == 41


def test_id_set_mismatch_at_same_generation_triggers_rebuild(store_with_bows):
    store, bows = store_with_bows
    index, _ = check(store)
    index.remove([int(next(iter(index.ids())))])
    index.save()  # same generation, one id missing (e.g. a hand-edited file)
    rebuilt, consistency = check(store)
    assert consistency.rebuilt and "ids" in consistency.reason and rebuilt.ntotal == 40


def test_corrupt_index_or_sidecar_is_rebuilt(store_with_bows):
    store, bows = store_with_bows
    check(store)
    store.index_path.write_bytes(b"not a faiss index")
    index, consistency = check(store)
    assert consistency.rebuilt and "unreadable" in consistency.reason and index.ntotal == 40
    sidecar = store.index_path.with_name(store.index_path.name + ".json")
    sidecar.write_text(json.dumps({"format": "something-else"}))
    index, consistency = check(store)
    assert consistency.rebuilt and index.ntotal == 40


def test_other_vocabulary_is_not_indexed(store_with_bows):
    store, bows = store_with_bows
    index, _ = ensure_consistent(store, DIM, descriptor_model="m", vocabulary_version="another")
    assert index.ntotal == 0
    index, consistency = check(store)
    assert consistency.rebuilt and "holds" in consistency.reason and index.ntotal == 40


def test_rebuild_from_database_searches_like_the_vectors(store_with_bows):
    store, bows = store_with_bows
    index = rebuild_from_database(store, DIM, descriptor_model="m", vocabulary_version="v", save=False)
    found = index.search(bows[9], k=3)
    assert found.ids[0] == 10  # image ids start at 1


def test_kind_follows_the_size_when_rebuilt():
    bows = random_bows(400, seed=7)
    index = BowIndex(DIM, ivf_threshold=300)
    index.add(np.arange(250), bows[:250])
    assert index.kind == "flat" and not index.needs_rebuild()
    index.add(np.arange(250, 400), bows[250:])
    assert index.needs_rebuild()  # flat past the threshold
    index.rebuild(np.arange(400), bows)
    assert index.kind == "ivf" and not index.needs_rebuild()
    index.remove(np.arange(300))
    assert index.needs_rebuild()  # 100 vectors: exact search again
