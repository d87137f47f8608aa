"""Enrolling photos so that, after a crash, they are either all fully enrolled (database rows +
signatures + index entries) or all absent — one photo, or the several photos of one request
(`enroll_images`):

1. decode and compute the signature (and the companion's, `SignatureMaker`), outside any transaction (nothing written yet); the photo
   (and mask) is stored content-addressed and durably (`photo_files`);
2. one database transaction inserts every image and its signature rows — and, for a new surface
   (`NewSurface`), the surface (and its tree) too, so no crash leaves a surface without photos or
   with some of them —, bumps ``index_generation`` and, for a bulk job, marks its enrollment item
   done with the image id; commit (fsync, WAL);
3. the in-memory index gets the vectors and the new generation, and is saved (`IndexSync.apply`).

A new surface without a label gets the tree's next free frame name inside that transaction, with
the tree row locked; (tree, label) is unique in the schema, so should two writers still pick one
name, the second transaction fails and is run again with the next name (`LABEL_ATTEMPTS`). Unless
`allow_duplicate`, a photo whose bytes are enrolled on any surface is refused (`DuplicateImage`
naming it); on its own surface it is refused always.

A caller's own rows can commit with the enrollment (`InTransaction`: the request's answer, kept
for its Idempotency-Key, so a process killed after the commit leaves that answer to replay and
never a write its retry would refuse as a duplicate); the compensating transaction below undoes
them with the images.

A crash after 2 and before 3 leaves an index file whose generation is behind the database; the
next `IndexSync.ensure_consistent` rebuilds it. If step 3 fails in the running process (disk
full, ...), the images are deleted again in a compensating transaction and the error is raised; if
even that fails, the index is rebuilt from the database. No path leaves a row that the index
silently lacks. A photo file written for an enrollment that did not commit is removed again
unless another row references it — only a file this enrollment created: one that was there
already may be another process's photo of the same bytes, not committed yet, and is left to the
graced sweep (`sweep_orphans`). A full disk at any write (photo, commit, index save) raises
`StorageFull` after that clean-up.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from indexer.core.channels import needs_colour
from indexer.core.files import sha256_bytes
from indexer.core.imageio import decode_image, photo_size
from indexer.serving.catalogue_edits import get_or_create_tree, new_surface_label
from indexer.serving.errors import AlreadyExists, DuplicateImage, InvalidRequest, UnknownSurface, UnknownTree
from indexer.serving.index_sync import IndexSync
from indexer.serving.photo_files import remove_unreferenced, store_mask, store_photo
from indexer.serving.signature_maker import SignatureMaker
from indexer.serving.signature_rows import signature_records
from indexer.serving.storage_full import storage_full_guard
from indexer.store.schema import EnrollmentItem, ImageRecord, Surface, Tree

log = logging.getLogger("barkid.enrollment")

# Transactions tried for a surface whose label is chosen here (each losing a race takes the next).
LABEL_ATTEMPTS = 5


@dataclass(frozen=True)
class NewSurface:
    """A surface created in the transaction of its first photo: `label` (None: the tree's next
    free frame name), on tree `tree_id`, or on the tree `tree_ref` (created when absent). With
    `existing_ok` the photo goes to that tree's surface of that label when there is one (bulk
    jobs); else that is AlreadyExists."""

    label: str | None
    tree_id: int | None = None
    tree_ref: str | None = None
    existing_ok: bool = False


SurfaceTarget = int | NewSurface


@dataclass(frozen=True)
class InTransaction:
    """The caller's writes that commit and roll back with the enrollment: `on_commit(session,
    image_ids)` runs in its transaction once the rows are flushed, before the commit (raising
    aborts the enrollment); `on_undo(session)` in the compensating transaction that deletes them."""

    on_commit: Callable[[Session, list[int]], None]
    on_undo: Callable[[Session], None]


@dataclass(frozen=True)
class PhotoToEnroll:
    """One photo of an enrollment: its bytes and name; `image` (H, W, 3) uint8 BGR or (H, W)
    grey when the caller already decoded them; `mask` (H, W) uint8 255 = bark; `enrollment_item_id`: the bulk
    item marked done with it; `signatures`: its (signature, companion) when another process
    already made them with the maker's settings (`SignatureMaker.signatures`)."""

    data: bytes
    name: str = "upload"
    image: np.ndarray | None = None
    mask: np.ndarray | None = None
    enrollment_item_id: int | None = None
    signatures: tuple | None = None


@dataclass
class _Described:
    """A photo ready for the transaction: its digest, size (W, H), signatures and stored files
    (`created`: those of them this enrollment wrote, the only ones it may remove again)."""

    photo: PhotoToEnroll
    digest: str
    size: tuple[int, int]
    signature: object
    companion: object
    files: list[Path]
    created: list[Path]


def enroll_image(sync: IndexSync, maker: SignatureMaker, surface_id: SurfaceTarget, image_bytes: bytes,
                 name: str = "upload", *, gv_alpha: int, image: np.ndarray | None = None,
                 mask: np.ndarray | None = None, enrollment_item_id: int | None = None,
                 allow_duplicate: bool = True, signatures: tuple | None = None) -> int:
    """Enroll one photo on an existing surface (an id) or a `NewSurface`; returns the new image id
    (`enroll_images` with one `PhotoToEnroll`)."""
    if not isinstance(image_bytes, (bytes, bytearray, memoryview)):
        raise InvalidRequest("image_bytes must be bytes")
    photo = PhotoToEnroll(bytes(image_bytes), name, image, mask, enrollment_item_id, signatures)
    return enroll_images(sync, maker, surface_id, [photo], gv_alpha=gv_alpha, allow_duplicate=allow_duplicate)[0]


def enroll_images(sync: IndexSync, maker: SignatureMaker, surface_id: SurfaceTarget,
                  photos: Sequence[PhotoToEnroll], *, gv_alpha: int, allow_duplicate: bool = True,
                  with_commit: InTransaction | None = None) -> list[int]:
    """Enroll every photo on an existing surface (an id) or a `NewSurface`, in one transaction:
    all of them (and the new surface, and `with_commit`'s rows) or none. Returns the new image ids
    in order.

    Without `allow_duplicate`, bytes enrolled on another surface are refused too. Raises
    ImageError (bad bytes), UnknownSurface, DuplicateImage; on any error nothing is left in the
    database or the index, and the photo files written for it are removed (a crash leaves them to
    the start-up sweep of unreferenced files).
    """
    if not photos:
        raise InvalidRequest("no photos to enroll")
    store = sync.store
    described: list[_Described] = []
    try:
        for photo in photos:
            described.append(_describe(store, maker, surface_id, photo, allow_duplicate))
    except BaseException:
        _remove_files(sync, [f for d in described for f in d.created])
        raise
    written = [f for d in described for f in d.created]
    with sync.lock:
        try:
            previous, generation, image_ids, created = _commit_with_label_retries(
                store, maker, surface_id, described, allow_duplicate, gv_alpha, with_commit)
        except BaseException:
            _remove_files(sync, written)
            raise
        # Committed. A delete of the last other row with these bytes may have unlinked a file
        # between its write and this commit: write it again (both hold the lock around the commit).
        for item in described:
            _restore_files(sync, item.files, item.digest, item.photo.data, item.photo.mask)
        # Now the index; on failure undo the database (or rebuild the index).
        bows = np.stack([item.signature.bow for item in described])
        try:
            sync.apply(previous, generation, lambda index: index.add(image_ids, bows))
        except BaseException:
            _undo_enrollment(sync, image_ids, written, created, with_commit)
            raise
    return image_ids


def _describe(store, maker: SignatureMaker, surface_id: SurfaceTarget, photo: PhotoToEnroll,
              allow_duplicate: bool) -> _Described:
    """Decode, check, describe and durably store one photo, outside any transaction."""
    image = photo.image
    if image is None:
        image = decode_image(photo.data, name=photo.name, max_side=maker.conf.max_side,
                             grey=not needs_colour(maker.conf.channel))
    digest = sha256_bytes(photo.data)
    with store.sessionmaker() as session:  # fail fast, before the costly signature
        _check_surface(session, surface_id, digest, allow_duplicate)
    signature, companion = maker.signatures(image, photo.mask) if photo.signatures is None else photo.signatures
    item = _Described(photo, digest, photo_size(image), signature, companion, [], [])
    with storage_full_guard(f"the photo {photo.name}"):
        item.files.append(store_photo(store.data_dir, digest, photo.data, item.created))
        if photo.mask is not None:
            item.files.append(store_mask(store.data_dir, digest, photo.mask, item.created))
    return item


def _commit_with_label_retries(store, maker: SignatureMaker, surface_id: SurfaceTarget,
                               described: list[_Described], allow_duplicate: bool, gv_alpha: int,
                               with_commit: InTransaction | None) -> tuple[int, int, list[int], int | None]:
    """`_commit_images`, run again when a label chosen here lost a race (`LABEL_ATTEMPTS`); an
    IntegrityError left is the checks' own error, or InvalidRequest."""
    chosen_here = isinstance(surface_id, NewSurface) and surface_id.label is None
    for attempt in range(LABEL_ATTEMPTS):
        rows = [signature_records(d.signature, d.companion, maker, gv_alpha) for d in described]  # fresh rows
        try:
            return _commit_images(store, surface_id, described, rows, allow_duplicate, with_commit)
        except IntegrityError as error:
            if chosen_here and attempt < LABEL_ATTEMPTS - 1:
                continue
            with store.sessionmaker() as session:
                for item in described:
                    _check_surface(session, surface_id, item.digest, allow_duplicate)
            raise InvalidRequest(f"could not enroll {described[0].photo.name}: {error.orig}") from error
    raise AssertionError("unreachable")


def _commit_images(store, surface_id: SurfaceTarget, described: list[_Described], signature_rows: list,
                   allow_duplicate: bool, with_commit: InTransaction | None) -> tuple[int, int, list[int], int | None]:
    """The enrollment's one transaction (see the module); (previous generation, new generation,
    image ids, the surface id when it was created here) once committed."""
    created: int | None = None
    image_ids: list[int] = []
    with storage_full_guard(f"the photo {described[0].photo.name}"), store.session() as session:
        target = surface_id
        for item, rows in zip(described, signature_rows, strict=True):
            target = _check_surface(session, target, item.digest, allow_duplicate)
            if isinstance(target, NewSurface):
                target = created = _create_surface(session, target)
            photo, mask_file = item.files[0], item.files[1] if len(item.files) > 1 else None
            record = ImageRecord(surface_id=target, sha256=item.digest, file_name=item.photo.name[:500],
                                 path=photo.as_posix(), mask_path=mask_file.as_posix() if mask_file else None,
                                 width=item.size[0], height=item.size[1], bytes=len(item.photo.data))
            session.add(record)
            session.flush()
            for row in rows:
                row.image_id = record.id
                session.add(row)
            if item.photo.enrollment_item_id is not None:
                _mark_item_done(session, item.photo.enrollment_item_id, record.id, target)
            image_ids.append(int(record.id))
        previous = store.index_generation(session)
        generation = store.bump_index_generation(session, added=image_ids)
        if with_commit is not None:
            with_commit.on_commit(session, image_ids)
    return previous, generation, image_ids, created


def _check_surface(session: Session, target: SurfaceTarget, digest: str,
                   allow_duplicate: bool = True) -> SurfaceTarget:
    """Raise unless a photo with `digest` may go to `target`; returns the surface id (an
    existing surface) or the `NewSurface` still to create (its label chosen when it had none)."""
    if isinstance(target, NewSurface):
        # The tree row is locked (FOR NO KEY UPDATE; SQLite: its one writer) until the transaction
        # ends: a second process creating a surface on the same tree waits, then sees this label.
        if target.tree_id is not None:
            tree = session.get(Tree, target.tree_id, with_for_update={"key_share": True})
            if tree is None:
                raise UnknownTree(f"no tree {target.tree_id}")
        else:
            tree = session.scalars(select(Tree).where(Tree.external_ref == target.tree_ref)
                                   .with_for_update(key_share=True)).first()
        if target.label is None:
            if tree is None:
                raise InvalidRequest("a surface without a label needs a known tree")
            labels = set(session.scalars(select(Surface.label).where(Surface.tree_id == tree.id)).all())
            target = replace(target, label=new_surface_label(tree, None, labels))
        existing_surface = None if tree is None else session.scalars(select(Surface.id).where(
            Surface.tree_id == tree.id, Surface.label == target.label)).first()
        if existing_surface is None:
            _check_duplicate(session, None, digest, allow_duplicate)
            return target
        if not target.existing_ok:
            raise AlreadyExists(f"tree {tree.id} already has a surface labelled {target.label!r}")
        surface_id = int(existing_surface)
    else:
        surface_id = int(target)
        if session.get(Surface, surface_id) is None:
            raise UnknownSurface(f"no surface {surface_id}")
    _check_duplicate(session, surface_id, digest, allow_duplicate)
    return surface_id


def _check_duplicate(session: Session, surface_id: int | None, digest: str, allow_duplicate: bool) -> None:
    """DuplicateImage when `digest` is enrolled on `surface_id` (None: a new surface), or, unless
    `allow_duplicate`, on any surface (the oldest such image is named)."""
    query = select(ImageRecord.id, ImageRecord.surface_id).where(ImageRecord.sha256 == digest)
    if allow_duplicate:
        if surface_id is None:
            return
        query = query.where(ImageRecord.surface_id == surface_id)
    existing = session.execute(query.order_by(ImageRecord.id).limit(1)).first()
    if existing is not None:
        raise DuplicateImage(int(existing[0]), int(existing[1]))


def _create_surface(session: Session, new: NewSurface) -> int:
    """Insert the surface (and the tree of `tree_ref` when absent) in `session`; its id."""
    tree_id = new.tree_id
    if tree_id is None:
        if not new.tree_ref:
            raise InvalidRequest(f"no tree given for the new surface {new.label!r}")
        tree_id = get_or_create_tree(session, new.tree_ref).id
    surface = Surface(tree_id=tree_id, label=new.label)
    session.add(surface)
    session.flush()
    return int(surface.id)


def _remove_files(sync: IndexSync, written: list[Path]) -> None:
    """Remove the photo files an enrollment that did not commit created, unless another row
    references them (caller holds `sync.lock`, or the files were not committed anywhere)."""
    with sync.lock:
        try:
            remove_unreferenced(sync.store, [p.as_posix() for p in written])
        except Exception:  # an orphan is swept on the next start
            log.exception("could not remove the photo files of a failed enrollment")


def _restore_files(sync: IndexSync, written: list[Path], digest: str, image_bytes: bytes,
                   mask: np.ndarray | None) -> None:
    data_dir = sync.store.data_dir
    try:
        if written and not (data_dir / written[0]).exists():
            store_photo(data_dir, digest, image_bytes)
        if len(written) > 1 and not (data_dir / written[1]).exists() and mask is not None:
            store_mask(data_dir, digest, mask)
    except OSError:  # the enrollment stands (committed); only `barkid index reindex` needs the file
        log.exception("could not write the photo file %s again", written[0])


def _mark_item_done(session: Session, item_id: int, image_id: int, surface_id: int) -> None:
    item = session.get(EnrollmentItem, item_id)
    if item is None:
        raise InvalidRequest(f"no enrollment item {item_id}")
    item.status = "done"
    item.error = None
    item.image_id = image_id
    item.surface_id = surface_id


def _undo_enrollment(sync: IndexSync, image_ids: list[int], written: list[Path], created: int | None,
                     with_commit: InTransaction | None) -> None:
    """The index write failed after the commit: delete the images again (with the surface created
    for them, and their files), else rebuild the index in memory from the database (its file is
    then caught up later)."""
    store = sync.store
    try:
        with store.session() as session:
            session.execute(delete(ImageRecord).where(ImageRecord.id.in_(image_ids)))
            if created is not None:
                session.execute(delete(Surface).where(Surface.id == created))
            if with_commit is not None:
                with_commit.on_undo(session)
            generation = store.bump_index_generation(session, removed=image_ids)
    except Exception:  # the rows stay (e.g. the database's disk is full too): index them
        log.warning("could not undo the enrollment of images %s; they stay enrolled", image_ids)
        try:
            sync.rebuild()
        except Exception:
            pass  # served from memory; the file is rebuilt on the next start
        return
    sync.index.remove(image_ids)
    sync.index.generation = generation
    _remove_files(sync, written)
    try:
        sync.flush()
    except Exception:
        pass  # the previous file stays; its generation is behind, so the next start rebuilds
