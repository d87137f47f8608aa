"""`benchmarks/grow_copies.py`: a gallery grown with copies of enrolled photos' rows (cost figures
only) — each copy a new tree, surface and image with every signature row and its BoW, logged in
the index change log, a rerun continuing where the last stopped, and the vote index of the copies
built from their sources."""

from __future__ import annotations

import numpy as np
from sqlalchemy import func, select

from benchmarks.grow_copies import build_votes, grow
from indexer.store.blobs import encode_bow, encode_descriptors, encode_keypoints
from indexer.store.database import Store
from indexer.store.index_changes import changes_since
from indexer.store.schema import ImageRecord, SignatureBow, SignatureRecord, Surface, Tree
from indexer.store.vote_index import database_descriptors


def _enroll(store: Store, ref: str, photos: int, rng: np.random.Generator, dim: int = 8, n: int = 5) -> None:
    """One tree with one surface of `photos` photos, each with a SIFT row (with BoW) and a
    companion row (without)."""
    with store.session() as session:
        tree = Tree(external_ref=ref)
        session.add(tree)
        session.flush()
        surface = Surface(tree_id=tree.id, label=f"{ref}_frame-1")
        session.add(surface)
        session.flush()
        for p in range(photos):
            image = ImageRecord(surface_id=surface.id, sha256=f"{ref}{p}".ljust(64, "0"), width=10, height=10, bytes=1)
            session.add(image)
            session.flush()
            for model, dtype in (("sift:test", "uint8"), ("deepbark:test", "float16")):
                rows, cols, kind, blob = encode_descriptors(rng.integers(0, 255, (n + p, dim)).astype(np.float32), dtype)
                record = SignatureRecord(image_id=image.id, descriptor_model=model, n=n + p,
                                         keypoints=encode_keypoints(rng.random((n + p, 4))), descriptor_rows=rows,
                                         descriptor_cols=cols, descriptor_dtype=kind, descriptors=blob)
                if model == "sift:test":
                    record.bow = encode_bow(rng.random(16))
                session.add(record)
            store.index_generation(session)
        store.bump_index_generation(session, added=[])


def _rows(store: Store) -> list[tuple]:
    """(tree ref, surface label, sha256, model, descriptor blob, bow blob) of every signature."""
    query = (select(Tree.external_ref, Surface.label, ImageRecord.sha256, SignatureRecord.descriptor_model,
                    SignatureRecord.descriptors, SignatureBow.bow)
             .join(Surface, Surface.tree_id == Tree.id).join(ImageRecord, ImageRecord.surface_id == Surface.id)
             .join(SignatureRecord, SignatureRecord.image_id == ImageRecord.id)
             .outerjoin(SignatureBow, SignatureBow.signature_id == SignatureRecord.id))
    with store.sessionmaker() as session:
        return [tuple(r) for r in session.execute(query).all()]


def test_each_copy_is_a_new_tree_surface_and_image_with_every_row_of_its_source(tmp_path):
    store = Store(None, tmp_path / "data")
    rng = np.random.default_rng(0)
    for t in range(2):
        _enroll(store, f"T{t}", 2, rng)
    source = {(sha, model): (blob, bow) for _, _, sha, model, blob, bow in _rows(store)}
    generation = store.index_generation()
    assert grow(store, 10, chunk=3) == 10
    rows = _rows(store)
    copies = [r for r in rows if r[0].startswith("COPY-")]
    assert len(copies) == 6 * 2  # six copied photos, two models each
    assert all((blob, bow) == source[(sha, model)] for _, _, sha, model, blob, bow in copies)
    assert sum(bow is not None for *_, bow in copies) == 6  # the companion rows carry no BoW
    with store.sessionmaker() as session:
        surfaces_a_tree = session.execute(select(func.count()).select_from(Surface).group_by(Surface.tree_id)).all()
        photos_a_surface = session.execute(select(func.count()).select_from(ImageRecord)
                                           .group_by(ImageRecord.surface_id)).all()
    assert {n for (n,) in surfaces_a_tree} == {1}
    assert sorted(n for (n,) in photos_a_surface) == [1] * 6 + [2, 2]
    changes = changes_since(store, generation)
    assert changes is not None and len(changes.added) == 6 and not changes.removed
    store.dispose()


def test_a_rerun_continues_from_the_copies_committed(tmp_path):
    store = Store(None, tmp_path / "data")
    rng = np.random.default_rng(1)
    for t in range(3):
        _enroll(store, f"T{t}", 1, rng)
    assert grow(store, 5, chunk=2) == 5
    assert grow(store, 5, chunk=2) == 5  # nothing left to do
    assert grow(store, 8, chunk=2) == 8  # copy 1 finished with another chunk size, copy 2 begun
    refs = sorted(r[0] for r in _rows(store) if r[3] == "sift:test")
    assert refs == sorted(["T0", "T1", "T2"] + [f"COPY-1-{i}" for i in (1, 2, 3)] + [f"COPY-2-{i}" for i in (1, 2)])
    store.dispose()


def test_the_vote_index_of_copies_holds_every_photo_and_encodes_a_copy_as_its_source(tmp_path):
    store = Store(None, tmp_path / "data")
    rng = np.random.default_rng(2)
    for t in range(2):
        _enroll(store, f"T{t}", 2, rng, dim=128, n=100)
    grow(store, 12, chunk=3)
    _enroll(store, "LATER", 1, rng, dim=128, n=100)  # enrolled after the gallery grew: not a copy
    index = build_votes(store, "sift:test", flat_max=100, pq_m=8, train_vectors=400)
    assert index.kind == "ivfpq" and index.generation == store.index_generation()
    with store.sessionmaker() as session:
        held = {int(i): int(n) for i, n in session.execute(select(SignatureRecord.image_id, SignatureRecord.n)
                                                           .where(SignatureRecord.descriptor_model == "sift:test"))}
    assert index.image_ids() == set(held) and index.ntotal == sum(held.values())
    query = database_descriptors(store, "sift:test", [1])[1]
    found = index.search(query, 3)
    assert 1 in found.ids.tolist() and np.unique(found.votes).size == 1  # the source and its two copies tie
    later = max(held)
    assert index.search(database_descriptors(store, "sift:test", [later])[later], 1).ids.tolist() == [later]
    store.dispose()
