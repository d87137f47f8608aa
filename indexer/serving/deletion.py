"""Deleting images, surfaces and trees: rows (cascading to images and signatures) and index entries.

The stored photo files stay: they are content-addressed, so one file may back the images of
several surfaces, and `barkid index reindex` reads them again.
"""

from __future__ import annotations

from collections.abc import Iterable

from sqlalchemy import Delete, Select, delete, select

from indexer.serving.errors import UnknownSurface, UnknownTree
from indexer.serving.index_sync import IndexSync
from indexer.store.schema import ImageRecord, Surface, Tree


def _delete_where(sync: IndexSync, image_ids_query: Select[tuple[int]], statement: Delete) -> int:
    """Run `statement` (cascading to images) and drop the images from the index; -1 when it
    deleted nothing (nothing is changed then)."""
    store = sync.store
    with sync.lock:
        with store.session() as session:
            ids = [int(i) for i in session.scalars(image_ids_query).all()]
            if session.execute(statement).rowcount == 0:
                session.rollback()
                return -1
            previous = store.index_generation(session)
            generation = store.bump_index_generation(session)
        sync.apply(previous, generation, lambda index: index.remove(ids))
        return len(ids)


def delete_images(sync: IndexSync, image_ids: Iterable[int]) -> int:
    """Delete images (rows, signatures) and their index entries; returns how many existed."""
    ids = [int(i) for i in image_ids]
    if not ids:
        return 0
    removed = _delete_where(sync, select(ImageRecord.id).where(ImageRecord.id.in_(ids)),
                            delete(ImageRecord).where(ImageRecord.id.in_(ids)))
    return max(removed, 0)


def delete_surface(sync: IndexSync, surface_id: int) -> int:
    """Delete a surface with its images; returns the number of images removed.
    Raises UnknownSurface when it does not exist."""
    removed = _delete_where(sync, select(ImageRecord.id).where(ImageRecord.surface_id == surface_id),
                            delete(Surface).where(Surface.id == surface_id))
    if removed < 0:
        raise UnknownSurface(f"no surface {surface_id}")
    return removed


def delete_tree(sync: IndexSync, tree_id: int) -> int:
    """Delete a tree with its surfaces and images; returns the number of images removed.
    Raises UnknownTree when it does not exist."""
    removed = _delete_where(sync, select(ImageRecord.id).join(Surface).where(Surface.tree_id == tree_id),
                            delete(Tree).where(Tree.id == tree_id))
    if removed < 0:
        raise UnknownTree(f"no tree {tree_id}")
    return removed
