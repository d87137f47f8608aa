"""Deleting images, surfaces and trees: rows (cascading to images and signatures), index entries
and, after the commit, the photo files no remaining row references.

Photo files are content-addressed, so one file may back the images of several surfaces: a file
is unlinked only after the commit, and only when no row references it any more
(`photo_files.remove_unreferenced`). A crash between the commit and the unlink leaves an orphan
file, which the start-up sweep removes. The delete holds the index lock, as enrollment does
around its commit, so a photo being enrolled with the same bytes is never unlinked under it.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

from sqlalchemy import Delete, Select, delete, select

from indexer.serving.errors import UnknownSurface, UnknownTree
from indexer.serving.index_sync import IndexSync
from indexer.serving.photo_files import remove_unreferenced
from indexer.serving.storage_full import is_storage_full, storage_full_guard
from indexer.store.schema import ImageRecord, Surface, Tree

log = logging.getLogger("barkid.deletion")


def _delete_where(sync: IndexSync, image_ids_query: Select[tuple[int]], statement: Delete) -> int:
    """Run `statement` (cascading to images), drop the images from the index and remove their
    unreferenced photo files; -1 when it deleted nothing (nothing is changed then)."""
    store = sync.store
    with sync.lock:
        with storage_full_guard("the deletion"), store.session() as session:
            rows = session.execute(image_ids_query).all()
            ids = [int(r[0]) for r in rows]
            if session.execute(statement).rowcount == 0:
                session.rollback()
                return -1
            previous = store.index_generation(session)
            generation = store.bump_index_generation(session, removed=ids)
        # Committed: the deletion stands. An index file that cannot be saved now (full disk) is
        # behind the database and is rebuilt on the next start; the index in memory is current.
        try:
            sync.apply(previous, generation, lambda index: index.remove(ids))
        except Exception as error:
            if not is_storage_full(error):
                raise
            log.warning("deleted %d images, but the index file could not be saved: %s", len(ids), error)
        remove_unreferenced(store, [p for r in rows for p in r[1:]])
        return len(ids)


def _images(*where) -> Select:
    return select(ImageRecord.id, ImageRecord.path, ImageRecord.mask_path).where(*where)


def delete_images(sync: IndexSync, image_ids: Iterable[int]) -> int:
    """Delete images (rows, signatures, unreferenced files) and their index entries; returns how
    many existed."""
    ids = [int(i) for i in image_ids]
    if not ids:
        return 0
    removed = _delete_where(sync, _images(ImageRecord.id.in_(ids)),
                            delete(ImageRecord).where(ImageRecord.id.in_(ids)))
    return max(removed, 0)


def delete_surface(sync: IndexSync, surface_id: int) -> int:
    """Delete a surface with its images; returns the number of images removed.
    Raises UnknownSurface when it does not exist."""
    removed = _delete_where(sync, _images(ImageRecord.surface_id == surface_id),
                            delete(Surface).where(Surface.id == surface_id))
    if removed < 0:
        raise UnknownSurface(f"no surface {surface_id}")
    return removed


def delete_tree(sync: IndexSync, tree_id: int) -> int:
    """Delete a tree with its surfaces and images; returns the number of images removed.
    Raises UnknownTree when it does not exist."""
    removed = _delete_where(sync, _images(ImageRecord.surface_id.in_(
                                select(Surface.id).where(Surface.tree_id == tree_id))),
                            delete(Tree).where(Tree.id == tree_id))
    if removed < 0:
        raise UnknownTree(f"no tree {tree_id}")
    return removed
