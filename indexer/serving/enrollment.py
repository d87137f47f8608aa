"""Enrolling one photo so that, after a crash, it is either fully enrolled (database row +
signature + index entry) or absent:

1. decode and compute the signature, outside any transaction (nothing written yet); the photo
   (and mask) is stored content-addressed and durably (`photo_files`);
2. one database transaction inserts the image and its signature, bumps ``index_generation`` and,
   for a bulk job, marks its enrollment item done with the image id; commit (fsync, WAL);
3. the in-memory index gets the vector and the new generation, and is saved (`IndexSync.apply`).

A crash after 2 and before 3 leaves an index file whose generation is behind the database; the
next `IndexSync.ensure_consistent` rebuilds it. If step 3 fails in the running process (disk
full, ...), the image is deleted again in a compensating transaction and the error is raised; if
even that fails, the index is rebuilt from the database. No path leaves a row that the index
silently lacks.
"""

from __future__ import annotations

import numpy as np
from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from indexer.core.files import sha256_bytes
from indexer.core.imageio import decode_image
from indexer.serving.errors import DuplicateImage, IdentifyError, UnknownSurface
from indexer.serving.index_sync import IndexSync
from indexer.serving.photo_files import store_mask, store_photo
from indexer.serving.signature_maker import SignatureMaker
from indexer.serving.signature_rows import signature_record
from indexer.store.schema import EnrollmentItem, ImageRecord, Surface


def enroll_image(sync: IndexSync, maker: SignatureMaker, surface_id: int, image_bytes: bytes,
                 name: str = "upload", *, gv_alpha: int, image: np.ndarray | None = None,
                 mask: np.ndarray | None = None, enrollment_item_id: int | None = None) -> int:
    """Enroll one photo on an existing surface; returns the new image id.

    `image` (H, W, 3) uint8 BGR when the caller already decoded `image_bytes`; `mask` (H, W)
    uint8 255 = bark. With `enrollment_item_id`, that item is marked done with the image id
    in the same transaction. Raises ImageError (bad bytes), UnknownSurface, DuplicateImage;
    on any error nothing is left in the database or the index.
    """
    if not isinstance(image_bytes, (bytes, bytearray, memoryview)):
        raise IdentifyError("image_bytes must be bytes")
    store = sync.store
    image_bytes = bytes(image_bytes)
    if image is None:
        image = decode_image(image_bytes, name=name)
    digest = sha256_bytes(image_bytes)
    with store.sessionmaker() as session:  # fail fast, before the costly signature
        _check_surface(session, surface_id, digest)
    signature = maker.signature(image, mask)
    signature_row = signature_record(signature, maker, gv_alpha)
    photo = store_photo(store.data_dir, digest, image_bytes)
    mask_file = store_mask(store.data_dir, digest, mask) if mask is not None else None
    with sync.lock:
        try:
            with store.session() as session:
                _check_surface(session, surface_id, digest)
                record = ImageRecord(surface_id=surface_id, sha256=digest, file_name=name[:500],
                                     path=photo.as_posix(), mask_path=mask_file.as_posix() if mask_file else None,
                                     width=int(image.shape[1]), height=int(image.shape[0]),
                                     bytes=len(image_bytes))
                session.add(record)
                session.flush()
                signature_row.image_id = record.id
                session.add(signature_row)
                if enrollment_item_id is not None:
                    _mark_item_done(session, enrollment_item_id, record.id, surface_id)
                previous = store.index_generation(session)
                generation = store.bump_index_generation(session)
                image_id = int(record.id)
        except IntegrityError as error:
            with store.sessionmaker() as session:
                _check_surface(session, surface_id, digest)
            raise IdentifyError(f"could not enroll {name}: {error.orig}") from error
        # Committed. Now the index; on failure undo the database (or rebuild the index).
        try:
            sync.apply(previous, generation, lambda index: index.add([image_id], signature.bow[None, :]))
        except BaseException:
            _undo_enrollment(sync, image_id)
            raise
    return image_id


def _check_surface(session: Session, surface_id: int, digest: str) -> None:
    if session.get(Surface, surface_id) is None:
        raise UnknownSurface(f"no surface {surface_id}")
    existing = session.scalars(select(ImageRecord.id).where(
        ImageRecord.surface_id == surface_id, ImageRecord.sha256 == digest)).first()
    if existing is not None:
        raise DuplicateImage(int(existing), surface_id)


def _mark_item_done(session: Session, item_id: int, image_id: int, surface_id: int) -> None:
    item = session.get(EnrollmentItem, item_id)
    if item is None:
        raise IdentifyError(f"no enrollment item {item_id}")
    item.status = "done"
    item.error = None
    item.image_id = image_id
    item.surface_id = surface_id


def _undo_enrollment(sync: IndexSync, image_id: int) -> None:
    """The index write failed after the commit: delete the image again, else rebuild."""
    store = sync.store
    try:
        sync.index.remove([image_id])
        with store.session() as session:
            session.execute(delete(ImageRecord).where(ImageRecord.id == image_id))
            sync.index.generation = store.bump_index_generation(session)
        sync.index.save(sync.path)
    except Exception:
        try:
            sync.rebuild()
        except Exception:
            pass  # the next ensure_consistent (generation mismatch) rebuilds
