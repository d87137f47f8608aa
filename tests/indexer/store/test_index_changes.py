"""The index change log on a real SQLite file and a real PostgreSQL database (`-k postgres`): an
index behind the database catches up by the photos each generation added or removed (the BoW and
the vote index alike), and where the log cannot say what changed — a bump that lists nothing, a
generation pruned — it answers None so the caller rebuilds."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import delete

from indexer.store.blobs import encode_bow, encode_descriptors
from indexer.store.bow_index import catch_up, database_ids, ensure_consistent, rebuild_from_database
from indexer.store.database import Store
from indexer.store.index_changes import changes_since
from indexer.store.schema import ImageRecord, IndexChangeRecord, SignatureRecord
from indexer.store.vote_index import VoteIndex
from indexer.store.vote_index import catch_up as votes_catch_up
from indexer.store.vote_index import rebuild_from_database as votes_rebuild
from tests.indexer.store.conftest import add_tree_surface
from tests.indexer.store.test_bow_index import DIM, random_bows


def _enroll(store: Store, surface_id: int, bows: np.ndarray, start: int) -> list[int]:
    """One image per BoW, each in its own transaction with its generation, as enrollment does."""
    rng = np.random.default_rng(start)
    ids = []
    for i, bow in enumerate(bows):
        with store.session() as session:
            image = ImageRecord(surface_id=surface_id, sha256=f"{start + i:064x}", width=1, height=1, bytes=1)
            session.add(image)
            session.flush()
            rows, cols, dtype, blob = encode_descriptors(rng.integers(0, 255, (20, 128)).astype(np.uint8))
            session.add(SignatureRecord(image_id=image.id, descriptor_model="m", vocabulary_version="v", n=0,
                                        keypoints=b"", descriptor_rows=rows, descriptor_cols=cols,
                                        descriptor_dtype=dtype, descriptors=blob, bow=encode_bow(bow)))
            store.bump_index_generation(session, added=[image.id])
            ids.append(int(image.id))
    return ids


def _delete(store: Store, image_ids: list[int]) -> None:
    with store.session() as session:
        session.execute(delete(ImageRecord).where(ImageRecord.id.in_(image_ids)))
        store.bump_index_generation(session, removed=image_ids)


@pytest.fixture
def registry(database_url, tmp_path):
    store = Store(database_url, tmp_path)
    with store.session() as session:
        _, surface = add_tree_surface(session, "EL-tree-1", "EL-tree-1_frame-1")
        surface_id = surface.id
    ids = _enroll(store, surface_id, random_bows(30, seed=1), 0)
    yield store, surface_id, ids
    store.dispose()


def test_an_index_behind_catches_up_by_the_photos_changed_since(registry):
    store, surface_id, ids = registry
    index = rebuild_from_database(store, DIM, descriptor_model="m", vocabulary_version="v", save=False)
    votes = votes_rebuild(VoteIndex(128), store, "m")
    before = index.generation
    new = _enroll(store, surface_id, random_bows(3, seed=2), 100)  # another process's writes
    _delete(store, [ids[0], new[1]])
    changes = changes_since(store, before)
    assert (changes.generation, changes.added, changes.removed) == (before + 4, [new[0], new[2]], sorted([ids[0], new[1]]))
    assert catch_up(index, store, descriptor_model="m", vocabulary_version="v") == 4
    assert index.ids() == database_ids(store, "m", "v") and index.generation == store.index_generation()
    assert votes_catch_up(votes, store, "m") == (2, 1)
    assert votes.image_ids() == database_ids(store, "m", "v") and votes.generation == store.index_generation()


def test_an_index_file_behind_is_caught_up_on_load_without_a_rebuild(registry, tmp_path):
    store, surface_id, _ = registry
    path = tmp_path / "behind.bow.faiss"
    rebuild_from_database(store, DIM, path, descriptor_model="m", vocabulary_version="v")
    _enroll(store, surface_id, random_bows(2, seed=3), 200)
    index, consistency = ensure_consistent(store, DIM, path, descriptor_model="m", vocabulary_version="v")
    assert not consistency.rebuilt, consistency.reason
    assert index.ids() == database_ids(store, "m", "v") and index.generation == store.index_generation()


def test_a_change_the_log_cannot_list_or_a_pruned_generation_means_rebuild(registry):
    store, surface_id, _ = registry
    start = store.index_generation()
    with store.session() as session:
        store.bump_index_generation(session)  # e.g. a reindex: nothing listed
    assert changes_since(store, start) is None
    assert changes_since(store, start + 1) == changes_since(store, store.index_generation())
    _enroll(store, surface_id, random_bows(1, seed=4), 300)
    with store.session() as session:
        session.execute(delete(IndexChangeRecord).where(IndexChangeRecord.generation == start + 2))
    assert changes_since(store, start + 1) is None
    assert changes_since(store, start + 99) is None  # the database is behind the index
