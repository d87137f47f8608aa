"""Nothing left behind and a full disk answered honestly, on a real SQLite file, real FAISS and
real files: photo files go with their last row, a new surface is committed with its first photo,
the start-up sweep removes orphans, empty surfaces and stray temporary files, and a full tmpfs
refuses a write without leaving any part of it."""

from __future__ import annotations

import errno
import os
import sqlite3
import stat
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import func, select
from sqlalchemy.exc import OperationalError

from indexer.core.files import sha256_bytes
from indexer.core.imageio import ImageError, read_image
from indexer.core.signatures import compute_signature, make_backend
from indexer.core.vocabulary import train_vocabulary
from indexer.pipeline.demo import demo_signature_conf
from indexer.pipeline.photos import crop_synth_dataset
from indexer.serving.catalogue_edits import get_or_create_surface, get_or_create_tree, new_surface_label
from indexer.serving.enrollment import InTransaction, NewSurface, PhotoToEnroll
from indexer.serving.errors import AlreadyExists, StorageFull
from indexer.serving.housekeeping import remove_empty_surfaces, sweep
from indexer.serving.identifier import Identifier
from indexer.serving.photo_files import store_photo, sweep_orphans
from indexer.serving.storage_full import is_storage_full
from indexer.serving.vocabularies import save_vocabulary
from indexer.store.database import Store
from indexer.store.idempotency import Claimed, InFlight, claim, forget_answer, record_answer
from indexer.store.keys import create_api_key
from indexer.store.schema import EnrollmentItem, EnrollmentJob, ImageRecord, Surface, Tree
from models.files import TEMPORARY_NAME, pid_namespace, stray_temporaries, temporary_path, write_durable
from tests.support.tmpfs import fill, mounted_tmpfs


@dataclass
class Bench:
    root: Path
    photos: list[Path]
    vocabulary: object
    conf: object
    backend: object


@pytest.fixture(scope="module")
def bench(synth_small, tmp_path_factory) -> Bench:
    """SIFT crops of two surfaces and a small vocabulary trained on them."""
    root = tmp_path_factory.mktemp("left-behind")
    crops = crop_synth_dataset(synth_small, root / "crops", progress=False)
    photos = (sorted((crops / "EL-tree-1_frame-1").glob("*.jpg"))[:4]
              + sorted((crops / "RP-tree-1_frame-1").glob("*.jpg"))[:3])
    backend = make_backend("sift")
    conf = demo_signature_conf("sift")
    descriptors = [compute_signature(read_image(p), None, backend, conf).descriptors for p in photos[:3]]
    vocabulary = train_vocabulary(descriptors, k=64, seed=0, descriptor_model=backend.model_id)
    return Bench(root, photos, vocabulary, conf, backend)


def open_identifier(bench: Bench, data_dir: Path, index_path: Path | None = None,
                    database_url: str | None = None) -> Identifier:
    store = Store(database_url or f"sqlite:///{data_dir / 'barkid.sqlite'}", data_dir)
    save_vocabulary(store, bench.vocabulary, signature_conf=bench.conf)
    return Identifier.open(store, backend=bench.backend, index_path=index_path)


@pytest.fixture
def identifier(bench, tmp_path):
    identifier = open_identifier(bench, tmp_path / "data")
    yield identifier
    identifier.store.dispose()


def new_surface(store: Store, tree_ref: str, label: str) -> int:
    with store.session() as session:
        return get_or_create_surface(session, get_or_create_tree(session, tree_ref), label).id


def count(store: Store, model) -> int:
    with store.sessionmaker() as session:
        return int(session.scalar(select(func.count()).select_from(model)))


def photo_files(data_dir: Path) -> set[str]:
    folder = data_dir / "images"
    return {p.relative_to(data_dir).as_posix() for p in folder.rglob("*") if p.is_file()} if folder.exists() else set()


def dead_pid() -> int:
    """The pid of a process that has exited."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


# ---------------------------------------------------------------------------------- deletes


def test_deleting_an_image_removes_its_photo_file(identifier, bench):
    store = identifier.store
    surface = new_surface(store, "EL-tree-1", "EL-tree-1_frame-1")
    kept = identifier.enroll_image(surface, bench.photos[0].read_bytes(), bench.photos[0].name)
    gone = identifier.enroll_image(surface, bench.photos[1].read_bytes(), bench.photos[1].name)
    with store.sessionmaker() as session:
        kept_path, gone_path = (session.get(ImageRecord, i).path for i in (kept, gone))
    assert photo_files(store.data_dir) == {kept_path, gone_path}

    assert identifier.delete_images([gone]) == 1
    assert photo_files(store.data_dir) == {kept_path}
    assert identifier.delete_surface(surface) == 1
    assert photo_files(store.data_dir) == set()
    assert identifier.sync.index.ids() == set()


def test_a_photo_file_shared_by_two_surfaces_stays_until_its_last_row_is_deleted(identifier, bench):
    store = identifier.store
    first = new_surface(store, "EL-tree-1", "EL-tree-1_frame-1")
    second = new_surface(store, "RP-tree-1", "RP-tree-1_frame-1")
    data = bench.photos[2].read_bytes()
    a = identifier.enroll_image(first, data, "a.jpg")
    b = identifier.enroll_image(second, data, "b.jpg")
    with store.sessionmaker() as session:
        paths = {session.get(ImageRecord, i).path for i in (a, b)}
    assert len(paths) == 1 and photo_files(store.data_dir) == paths  # one content-addressed file

    with store.sessionmaker() as session:
        tree_of_first = session.get(Surface, first).tree_id
    assert identifier.delete_tree(tree_of_first) == 1
    assert photo_files(store.data_dir) == paths  # still referenced by the second surface's image
    assert identifier.delete_images([b]) == 1
    assert photo_files(store.data_dir) == set()


# ---------------------------------------------------------------------------------- new surfaces


def test_a_new_surface_is_committed_with_its_first_photo(identifier, bench):
    store = identifier.store
    with store.session() as session:
        tree_id = get_or_create_tree(session, "EL-tree-1").id
    with pytest.raises(ImageError):
        identifier.enroll_image(NewSurface("EL-tree-1_frame-1", tree_id=tree_id), b"not a photo", "bad.jpg")
    assert count(store, Surface) == 0 and count(store, ImageRecord) == 0

    image_id = identifier.enroll_image(NewSurface("EL-tree-1_frame-1", tree_id=tree_id),
                                       bench.photos[0].read_bytes(), bench.photos[0].name)
    with store.sessionmaker() as session:
        surface = session.get(Surface, session.get(ImageRecord, image_id).surface_id)
        assert (surface.label, surface.tree_id) == ("EL-tree-1_frame-1", tree_id)
    with pytest.raises(AlreadyExists):
        identifier.enroll_image(NewSurface("EL-tree-1_frame-1", tree_id=tree_id),
                                bench.photos[1].read_bytes(), bench.photos[1].name)
    # A bulk item names its tree by reference: tree and surface are created with the photo.
    bulk = identifier.enroll_image(NewSurface("RP-tree-9_frame-1", tree_ref="RP-tree-9", existing_ok=True),
                                   bench.photos[1].read_bytes(), bench.photos[1].name)
    again = identifier.enroll_image(NewSurface("RP-tree-9_frame-1", tree_ref="RP-tree-9", existing_ok=True),
                                    bench.photos[2].read_bytes(), bench.photos[2].name)
    with store.sessionmaker() as session:
        assert session.get(ImageRecord, bulk).surface_id == session.get(ImageRecord, again).surface_id
    assert count(store, Surface) == 2 and count(store, Tree) == 2


def test_a_failed_enrollment_removes_only_the_photo_files_it_created(bench, database_url, tmp_path):
    """Photos are content-addressed: the file of a photo already there may be another process's
    write of the same bytes, whose commit is still to come."""
    identifier = open_identifier(bench, tmp_path / "data", database_url=database_url)
    store = identifier.store
    try:
        surface = new_surface(store, "EL-tree-1", "EL-tree-1_frame-1")
        theirs, mine = bench.photos[0].read_bytes(), bench.photos[1].read_bytes()
        their_file = store.data_dir / store_photo(store.data_dir, sha256_bytes(theirs), theirs)
        photos = [PhotoToEnroll(theirs, "theirs.jpg"), PhotoToEnroll(mine, "mine.jpg"),
                  PhotoToEnroll(b"not a photo", "bad.jpg")]
        with pytest.raises(ImageError):
            identifier.enroll_images(surface, photos)
        assert their_file.exists()  # left to the graced sweep
        assert photo_files(store.data_dir) == {their_file.relative_to(store.data_dir).as_posix()}
        assert count(store, ImageRecord) == 0
    finally:
        store.dispose()


# ---------------------------------------------------------------------------------- start-up sweep


def test_the_sweep_removes_orphan_photo_files_and_stray_temporary_files(identifier, bench):
    store = identifier.store
    surface = new_surface(store, "EL-tree-1", "EL-tree-1_frame-1")
    image_id = identifier.enroll_image(surface, bench.photos[0].read_bytes(), bench.photos[0].name)
    with store.sessionmaker() as session:
        referenced = session.get(ImageRecord, image_id).path
    orphan = store.data_dir / "images" / "ab" / ("ab" * 32 + ".jpg")  # a crash between commit and unlink
    orphan.parent.mkdir(parents=True)
    orphan.write_bytes(b"\xff\xd8\xff orphan")
    two_hours_ago = time.time() - 7200
    os.utime(orphan, (two_hours_ago, two_hours_ago))
    young = store.data_dir / "images" / "ab" / ("ab" * 31 + "cd.jpg")  # written, its row not committed yet
    young.write_bytes(b"\xff\xd8\xff in progress")
    here = pid_namespace()
    stray = store.data_dir / "images" / "ab" / f".{orphan.name}.{dead_pid()}-{here}-0badc0de.tmp"
    stray.write_bytes(b"half a photo")
    stray_index = store.index_path.with_name(f".{store.index_path.name}.{dead_pid()}-{here}-12345678.tmp")
    stray_index.write_bytes(b"half an index")
    in_progress = store.data_dir / "images" / "ab" / f".{orphan.name}.{os.getpid()}-{here}-feedf00d.tmp"
    in_progress.write_bytes(b"a write of a live process")

    counts = sweep(store, grace_s=3600)
    assert counts["orphan_photo_files"] == 1 and counts["temporary_files"] == 2
    assert counts["orphans_kept_young"] == 1
    assert not orphan.exists() and not stray.exists() and not stray_index.exists()
    assert in_progress.exists()  # its writer is alive
    assert young.exists()  # younger than the grace age: perhaps another process's photo in progress
    assert (store.data_dir / referenced).exists()
    assert identifier.sync.index.ids() == {image_id}


def test_a_temporary_file_of_another_pid_namespace_is_judged_by_its_age_not_its_pid(tmp_path):
    """Replicas in containers share the data volume with pids of their own: a pid that is dead
    here may be another container's writer at work."""
    folder = tmp_path / "images" / "ab"
    folder.mkdir(parents=True)
    elsewhere = "0" * 8 if pid_namespace() != "0" * 8 else "f" * 8
    at_work = folder / f".{'ab' * 32}.jpg.{dead_pid()}-{elsewhere}-0badc0de.tmp"  # young, pid dead here
    unnamed = folder / f".{'ab' * 31}cd.jpg.{dead_pid()}-feedf00d.tmp"  # no namespace in the name, young
    abandoned = folder / f".{'ab' * 30}ef.jpg.{os.getpid()}-{elsewhere}-12345678.tmp"  # a pid alive here
    for path in (at_work, unnamed, abandoned):
        path.write_bytes(b"part of a photo")
    two_hours_ago = time.time() - 7200
    os.utime(abandoned, (two_hours_ago, two_hours_ago))

    assert stray_temporaries(tmp_path, grace_s=3600) == [abandoned]
    write_durable(folder / "done.jpg", b"\xff\xd8\xff")  # its own temporary name names this namespace
    assert TEMPORARY_NAME.match(temporary_path(folder / "x.jpg").name)["namespace"] == pid_namespace()


def test_an_empty_surface_left_by_a_crash_is_removed_and_its_label_reused(identifier, bench):
    store = identifier.store
    with store.session() as session:  # what a crash between two transactions left
        tree = get_or_create_tree(session, "EL-tree-1")
        session.add(Surface(tree_id=tree.id, label="EL-tree-1_frame-1"))
        waiting = Surface(tree_id=tree.id, label="EL-tree-1_frame-7")  # a queued bulk item's target
        session.add(waiting)
        session.flush()
        job = EnrollmentJob(status="queued", total=1, params={})
        session.add(job)
        session.flush()
        session.add(EnrollmentItem(job_id=job.id, file_name="x.jpg", status="queued", surface_id=waiting.id))
        tree_id = tree.id

    assert remove_empty_surfaces(store) == ["EL-tree-1_frame-1"]
    with store.sessionmaker() as session:
        tree = session.get(Tree, tree_id)
        taken = set(session.scalars(select(Surface.label).where(Surface.tree_id == tree_id)).all())
        assert taken == {"EL-tree-1_frame-7"}
        assert new_surface_label(tree, None, taken) == "EL-tree-1_frame-2"  # one surface left: next is 2
    # Without the surface that waits for its bulk item, the swept label is the next one again.
    with store.session() as session:
        session.get(EnrollmentItem, 1).status = "failed"
    assert remove_empty_surfaces(store) == ["EL-tree-1_frame-7"]
    with store.sessionmaker() as session:
        assert new_surface_label(session.get(Tree, tree_id), None, set()) == "EL-tree-1_frame-1"


def test_the_sweep_makes_the_database_and_index_files_private(identifier, bench):
    store = identifier.store
    surface = new_surface(store, "EL-tree-1", "EL-tree-1_frame-1")
    identifier.enroll_image(surface, bench.photos[0].read_bytes(), bench.photos[0].name)
    index = store.index_path
    wide = [store.data_dir / "barkid.sqlite", index, index.with_name(index.name + ".json")]
    for path in wide:
        os.chmod(path, 0o644)
    os.chmod(store.data_dir, 0o755)

    assert sweep(store, grace_s=3600)["permissions_fixed"] >= len(wide) + 1
    assert stat.S_IMODE(store.data_dir.stat().st_mode) == 0o700
    for path in wide + [p for p in (store.data_dir / "barkid.sqlite-wal", store.data_dir / "barkid.sqlite-shm")
                        if p.exists()]:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path


# ---------------------------------------------------------------------------------- full disk


def test_full_disk_errors_are_told_apart_from_other_errors():
    assert is_storage_full(OSError(errno.ENOSPC, "No space left on device"))
    assert is_storage_full(OSError(errno.EDQUOT, "Disk quota exceeded"))
    wrapped = OperationalError("INSERT", {}, sqlite3.OperationalError("database or disk is full"))
    assert is_storage_full(wrapped)
    assert not is_storage_full(OperationalError("INSERT", {}, sqlite3.OperationalError("database is locked")))
    assert not is_storage_full(OSError(errno.EACCES, "Permission denied"))
    assert not is_storage_full(ValueError("no"))


def test_a_full_disk_refuses_a_photo_and_leaves_nothing(bench, tmp_path):
    with mounted_tmpfs(tmp_path / "full", "8m") as root:
        identifier = open_identifier(bench, root / "data")
        store = identifier.store
        try:
            surface = new_surface(store, "EL-tree-1", "EL-tree-1_frame-1")
            identifier.enroll_image(surface, bench.photos[0].read_bytes(), bench.photos[0].name)
            rows, files = count(store, ImageRecord), photo_files(store.data_dir)
            index_bytes = store.index_path.read_bytes()
            filler = fill(root)

            with pytest.raises(StorageFull, match="not saved"):
                identifier.enroll_image(surface, bench.photos[1].read_bytes(), bench.photos[1].name)
            assert count(store, ImageRecord) == rows and photo_files(store.data_dir) == files
            assert not list(root.rglob(".*.tmp"))
            assert store.index_path.read_bytes() == index_bytes

            filler.unlink()
            image_id = identifier.enroll_image(surface, bench.photos[1].read_bytes(), bench.photos[1].name)
            assert count(store, ImageRecord) == rows + 1 and image_id in identifier.sync.index.ids()
        finally:
            store.dispose()


def test_an_index_save_on_a_full_disk_undoes_the_photo_and_keeps_the_previous_index(bench, tmp_path):
    with mounted_tmpfs(tmp_path / "full-index", "4m") as root:
        index_path = root / "bow.faiss"  # only the index on the small disk
        identifier = open_identifier(bench, tmp_path / "data", index_path=index_path)
        store = identifier.store
        try:
            surface = new_surface(store, "EL-tree-1", "EL-tree-1_frame-1")
            first = identifier.enroll_image(surface, bench.photos[0].read_bytes(), bench.photos[0].name)
            index_bytes = index_path.read_bytes()
            rows, files = count(store, ImageRecord), photo_files(store.data_dir)
            filler = fill(root)

            with pytest.raises(StorageFull, match="BoW index"):
                identifier.enroll_image(surface, bench.photos[1].read_bytes(), bench.photos[1].name)
            assert count(store, ImageRecord) == rows and photo_files(store.data_dir) == files
            assert index_path.read_bytes() == index_bytes and not list(root.glob(".*.tmp"))
            assert identifier.sync.index.ids() == {first}

            filler.unlink()
            second = identifier.enroll_image(surface, bench.photos[1].read_bytes(), bench.photos[1].name)
            assert identifier.sync.index.ids() == {first, second}
            assert identifier.sync.ensure_consistent().reason == "ok"  # the saved file matches the database
        finally:
            store.dispose()


def test_an_orphan_kept_as_young_is_swept_once_older_than_the_grace_age(identifier, bench):
    store = identifier.store
    orphan = store.data_dir / "images" / "ba" / ("ba" * 32 + ".jpg")
    orphan.parent.mkdir(parents=True)
    orphan.write_bytes(b"\xff\xd8\xff never committed")
    assert sweep_orphans(store, grace_s=3600)["orphans_kept_young"] == 1 and orphan.exists()
    two_hours_ago = time.time() - 7200
    os.utime(orphan, (two_hours_ago, two_hours_ago))
    assert sweep_orphans(store, grace_s=3600)["orphan_photo_files"] == 1 and not orphan.exists()


def test_writing_a_photo_whose_file_is_already_there_renews_its_age(bench, tmp_path):
    data = bench.photos[0].read_bytes()
    relative = store_photo(tmp_path, "ac" * 32, data)
    two_hours_ago = time.time() - 7200
    os.utime(tmp_path / relative, (two_hours_ago, two_hours_ago))
    assert store_photo(tmp_path, "ac" * 32, data) == relative  # the bytes are not written again,
    assert (tmp_path / relative).stat().st_mtime > time.time() - 60  # but a sweep now sees a young file


def test_an_enrollment_undone_after_its_commit_takes_back_the_answer_it_committed(bench, tmp_path):
    """The index save fails after the commit: the compensating transaction deletes the photo and
    puts the request's Idempotency-Key back in flight, so no retry replays an answer for nothing."""
    with mounted_tmpfs(tmp_path / "full-answer", "4m") as root:
        identifier = open_identifier(bench, tmp_path / "data", index_path=root / "bow.faiss")
        store = identifier.store
        try:
            with store.session() as session:
                key_id = create_api_key(session, "enroll")[1].id
            lease, ttl = timedelta(minutes=10), timedelta(hours=24)
            assert claim(store, key_id, "undone", "a" * 64, ttl=ttl, lease=lease) == Claimed()
            surface = new_surface(store, "EL-tree-1", "EL-tree-1_frame-1")
            identifier.enroll_image(surface, bench.photos[0].read_bytes(), bench.photos[0].name)
            answer = InTransaction(lambda session, ids: record_answer(session, key_id, "undone", 201, {}, b"{}"),
                                   lambda session: forget_answer(session, key_id, "undone"))
            filler = fill(root)
            with pytest.raises(StorageFull, match="BoW index"):
                identifier.enroll_images(surface, [PhotoToEnroll(bench.photos[1].read_bytes(), "second.jpg")],
                                         with_commit=answer)
            assert count(store, ImageRecord) == 1
            assert isinstance(claim(store, key_id, "undone", "a" * 64, ttl=ttl, lease=lease), InFlight)
            filler.unlink()
        finally:
            store.dispose()
