"""Staging of bulk jobs: every photo of a job is written under `<data_dir>/uploads/job-<token>/` and
fsynced, then one transaction inserts the job and one item per photo; only after that commit is the
request answered 202, so every acknowledged photo is on disk and in the database.

A retry is a new job over the failed and cancelled items whose photos are still kept: each photo is
hard-linked into the new job's folder, the job committed, then the old link removed, so a crash at
any point leaves the photo in one job or the other.

A folder no job names is what a request that never got its 202 left, or one another process is
filling right now: `sweep_unnamed_uploads` removes only those untouched for the grace age.
"""

from __future__ import annotations

import os
import secrets
import shutil
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from fastapi import UploadFile
from sqlalchemy import update
from sqlalchemy.orm import Session

from app.jobs.bark_id_zip import check_bark_id_zip, extract_member
from app.jobs.callbacks import new_delivery
from app.problems import BadArchive, BadRequest, JobNotEnded, NothingToRetry, PhotoTooLarge, TooManyPhotos, not_found
from app.settings import Settings
from app.uploads import human_bytes, safe_file_name
from indexer.core.files import fsync_dir, write_durable
from indexer.core.imageio import ImageError
from indexer.core.naming import surface_to_tree_ref
from indexer.serving.enrollment_jobs import PENDING, find_job, retry_candidates
from indexer.store.database import Store
from indexer.store.schema import EnrollmentItem, EnrollmentJob

# What a caller commits with a job, in its transaction once the job and its items are flushed
# (the request's idempotent answer): `on_commit(session, job)`.
OnCommit = Callable[[Session, EnrollmentJob], None]


@dataclass(frozen=True)
class BulkUpload:
    """The photos of one bulk request and where they go (the form of `POST /v1/enrollments`)."""

    photos: list[UploadFile]  # loose photos, empty parts left out
    archive: UploadFile | None = None  # a zip in the Bark-Id layout
    surface_id: int | None = None
    tree: str | None = None
    surface: str | None = None
    callback_url: str | None = None


@dataclass(frozen=True)
class StagedPhoto:
    """A photo written under the job's upload folder, and where it should be enrolled."""

    file_name: str  # as uploaded (or its path inside the zip)
    path: Path  # absolute path of the staged copy
    tree_ref: str | None = None
    surface_label: str | None = None
    surface_id: int | None = None



class JobStaging:
    """Writes the photos of a new or retried job under its own folder and commits the job."""

    def __init__(self, store: Store, settings: Settings) -> None:
        self.store = store
        self.settings = settings

    def stage_upload(self, upload: BulkUpload, *, key_id: int | None, params: dict[str, object],
                     on_commit: OnCommit | None = None) -> EnrollmentJob:
        """Stage every loose photo and every photo of the zip, then commit the job (and whatever
        `on_commit(session, job)` writes, in its transaction); nothing is left on disk when any
        photo is refused (413 too large or too many, 400 empty or a bad zip)."""
        staging = new_staging_dir(self.settings.uploads_dir)
        try:
            photos = self._write_photos(staging, upload)
            if upload.archive is not None:
                photos += self._extract_archive(staging, upload, taken=len(photos))
            if len(photos) > self.settings.max_bulk_files:
                raise TooManyPhotos(f"at most {self.settings.max_bulk_files} photos per bulk enrollment",
                                    max_photos=self.settings.max_bulk_files)
            if not photos:
                raise BadRequest("no photos to enroll")
            return self._commit(staging, photos, key_id=key_id, params=params, callback_url=upload.callback_url,
                                on_commit=on_commit)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise

    def _write_photos(self, staging: Path, upload: BulkUpload) -> list[StagedPhoto]:
        """The loose photos, each written durably under `staging` with its target."""
        max_bytes = self.settings.max_upload_bytes
        staged: list[StagedPhoto] = []
        for photo in upload.photos:
            name = photo.filename or f"photo-{len(staged) + 1}.jpg"
            if photo.size is not None and photo.size > max_bytes:
                raise PhotoTooLarge(f"{name}: file is larger than the {human_bytes(max_bytes)} "
                                    "allowed per photo", max_bytes=max_bytes)
            if photo.size == 0:
                raise ImageError(f"{name}: empty file (0 bytes)")
            tree_ref, label, surface_id = _target_of(name, upload.surface_id, upload.tree, upload.surface)
            path = _staged_path(staging, len(staged), name)
            photo.file.seek(0)
            write_durable(path, photo.file)
            staged.append(StagedPhoto(name, path, tree_ref, label, surface_id))
        return staged

    def _extract_archive(self, staging: Path, upload: BulkUpload, *, taken: int) -> list[StagedPhoto]:
        """The zip's photos, checked and extracted one by one under `staging` (400 bad-archive)."""
        settings, archive = self.settings, upload.archive
        assert archive is not None
        zip_path = staging / "upload.zip"
        archive.file.seek(0)
        write_durable(zip_path, archive.file)
        staged: list[StagedPhoto] = []
        try:
            members = check_bark_id_zip(zip_path, max_members=settings.max_bulk_files - taken,
                                        max_member_bytes=settings.max_upload_bytes,
                                        max_total_bytes=settings.max_zip_bytes,
                                        max_entries=settings.max_zip_entries)
            for member in members:
                tree_ref, label, surface_id = _target_of(member.name, upload.surface_id, upload.tree, None)
                path = _staged_path(staging, taken + len(staged), member.file_name)
                extract_member(zip_path, member, path, settings.max_upload_bytes)
                staged.append(StagedPhoto(member.name, path, tree_ref, label, surface_id))
        except ValueError as exc:
            raise BadArchive(f"{archive.filename or 'archive'}: {exc}") from None
        zip_path.unlink()
        return staged

    def stage_retry(self, job_id: int, *, key_id: int | None, on_commit: OnCommit | None = None) -> EnrollmentJob:
        """A new queued job over the failed and cancelled items of an ended job whose photos are kept.

        Each photo is hard-linked into the new job's folder, the job committed, then the old name
        removed (so the original items can be retried only once). The new job has the original's
        targets, descriptor model and callback URL, and `retry_of` = `job_id`. 404 unknown job,
        409 `job-not-ended` while it is queued or running, 409 `nothing-to-retry`. `on_commit` as
        `stage_upload`'s.
        """
        settings, data_dir = self.settings, self.settings.data_dir
        with self.store.sessionmaker() as session:
            job = find_job(session, job_id)
            if job is None:
                raise not_found("enrollment job", job_id)
            if job.status in PENDING:
                raise JobNotEnded(f"enrollment job {job_id} is {job.status}; retry it once it has ended "
                                  "(or cancel it first)", job_status=job.status)
            candidates = [(i.file_name, i.staged_path, i.tree_ref, i.surface_label, i.surface_id, i.id)
                          for i in retry_candidates(session, job_id)]
            params = {k: v for k, v in (job.params or {}).items() if k == "descriptor_model"}
            callback_url, status = job.callback_url, job.status
        kept = [c for c in candidates if c[1] and (data_dir / c[1]).is_file()]
        if not kept:
            why = ("it has no failed or cancelled item" if not candidates else
                   f"the photos of its {len(candidates)} failed or cancelled items are no longer kept "
                   f"(kept {settings.keep_failed_photos_hours:g} h after a job ends, and retried only once)")
            raise NothingToRetry(f"enrollment job {job_id} has nothing to retry: {why}", job_status=status)
        staging = new_staging_dir(settings.uploads_dir)
        old_paths: list[Path] = []
        moved: dict[int, str] = {}  # retried item id -> its staged path, cleared when the new job commits
        try:
            photos: list[StagedPhoto] = []
            for file_name, staged_path, tree_ref, label, surface_id, item_id in kept:
                old = data_dir / staged_path
                new = staging / old.name
                try:
                    _link_durably(old, new)
                except FileNotFoundError:  # removed meanwhile (a concurrent retry, or pruned)
                    continue
                old_paths.append(old)
                moved[item_id] = staged_path
                photos.append(StagedPhoto(file_name, new, tree_ref, label, surface_id))
            if not photos:
                raise NothingToRetry(f"enrollment job {job_id} has nothing to retry: its photos were just taken "
                                     "by another retry or removed", job_status=status)
            new_job = self._commit(staging, photos, key_id=key_id, params=params, callback_url=callback_url,
                                   retry_of=job_id, moved=moved, on_commit=on_commit)
        except RetryTaken:
            shutil.rmtree(staging, ignore_errors=True)
            raise NothingToRetry(f"enrollment job {job_id} has nothing to retry: its photos were just taken "
                                 "by another retry", job_status=status) from None
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        for old in old_paths:
            old.unlink(missing_ok=True)
        if old_paths:
            remove_if_empty(old_paths[0].parent)
        return new_job

    def _commit(self, staging: Path, photos: list[StagedPhoto], *, key_id: int | None, params: dict[str, object],
                callback_url: str | None = None, retry_of: int | None = None,
                moved: dict[int, str] | None = None, on_commit: OnCommit | None = None) -> EnrollmentJob:
        """Commit a queued job with one item per staged photo (after fsyncing the staging folder);
        paths are stored relative to `data_dir`. With `callback_url`, its delivery starts pending.
        `moved` (a retry): the retried items, whose staged path is cleared in the same transaction
        if still theirs; when another retry took one first, nothing is committed (409)."""
        fsync_dir(staging)
        fsync_dir(staging.parent)
        data_dir = self.settings.data_dir.resolve()
        with self.store.session() as session:
            for item_id, path in (moved or {}).items():
                if not session.execute(update(EnrollmentItem).where(
                        EnrollmentItem.id == item_id, EnrollmentItem.staged_path == path)
                        .values(staged_path=None)).rowcount:
                    raise RetryTaken(item_id)
            job = EnrollmentJob(status="queued", key_id=key_id, total=len(photos), retry_of=retry_of,
                                callback_url=callback_url,
                                callback=new_delivery() if callback_url else None,
                                params={**params, "staging": staging.resolve().relative_to(data_dir).as_posix()})
            session.add(job)
            session.flush()
            for photo in photos:
                session.add(EnrollmentItem(
                    job_id=job.id, file_name=photo.file_name[:1000], status="queued",
                    staged_path=photo.path.resolve().relative_to(data_dir).as_posix(),
                    tree_ref=photo.tree_ref, surface_label=photo.surface_label, surface_id=photo.surface_id))
            if on_commit is not None:
                session.flush()
                on_commit(session, job)
        return job


class RetryTaken(Exception):
    """A retried item's photo was moved to another retry job first (its transaction rolls back)."""


def new_staging_dir(uploads_dir: Path) -> Path:
    """A fresh folder for one job's photos (`uploads/job-<random>`)."""
    uploads_dir.mkdir(parents=True, exist_ok=True)
    path = uploads_dir / f"job-{secrets.token_hex(8)}"
    path.mkdir()
    return path


def _target_of(file_name: str, surface_id: int | None, tree: str | None, surface: str | None
               ) -> tuple[str | None, str | None, int | None]:
    """(tree_ref, surface_label, surface_id) of one photo: the form fields, else its folder."""
    if surface_id is not None:
        return None, None, surface_id
    if surface is not None:
        return tree or surface_to_tree_ref(surface), surface, None
    parts = PurePosixPath(file_name.replace("\\", "/")).parts
    if len(parts) >= 2:
        label = parts[-2]
        return tree or surface_to_tree_ref(label), label, None
    raise BadRequest(f"{file_name}: cannot tell which surface it belongs to; send `surface_id`, or "
                     "`surface` (and `tree`), or file names <tree>_<frame>/<photo>, or a zip in that layout")


def _staged_path(staging: Path, index: int, name: str) -> Path:
    """Where the `index`-th photo of a job is staged: numbered, so that equal names never clash."""
    return staging / f"{index:05d}_{safe_file_name(name)}"


def _link_durably(old: Path, new: Path) -> None:
    """`new` names the bytes of `old` (a hard link; a durable copy where links are refused)."""
    try:
        os.link(old, new)
    except FileNotFoundError:
        raise
    except OSError:
        with open(old, "rb") as source:
            write_durable(new, source)


def remove_if_empty(folder: Path) -> None:
    """Remove a job's upload folder once it holds no photo."""
    try:
        if folder.is_dir() and not any(p.is_file() for p in folder.iterdir()):
            shutil.rmtree(folder, ignore_errors=True)
    except OSError:
        pass


def last_modified(folder: Path) -> float:
    """The newest modification time of `folder` and everything under it (a file being written
    renews its own; a new entry renews the folder's)."""
    newest = folder.stat().st_mtime
    for root, folders, files in os.walk(folder):
        for name in (*folders, *files):
            try:
                newest = max(newest, os.stat(os.path.join(root, name), follow_symlinks=False).st_mtime)
            except FileNotFoundError:
                pass
    return newest


def sweep_unnamed_uploads(uploads_dir: Path, data_dir: Path, named: Iterable[str | None], *,
                          grace_s: float) -> tuple[int, int]:
    """Remove the upload folders no job names (`named`: the jobs' staging paths relative to
    `data_dir`, read before this is called) that nothing touched for `grace_s` seconds; a younger
    one may be another process's upload not yet committed. Returns (removed, kept as young)."""
    if not uploads_dir.is_dir():
        return 0, 0
    named = {n for n in named if n}
    data_dir = data_dir.resolve()
    cutoff = time.time() - grace_s
    removed = young = 0
    for folder in uploads_dir.iterdir():
        try:
            if not folder.is_dir() or folder.resolve().relative_to(data_dir).as_posix() in named:
                continue
            if last_modified(folder) > cutoff:
                young += 1
                continue
        except (FileNotFoundError, ValueError):
            continue
        shutil.rmtree(folder, ignore_errors=True)
        removed += 1
    return removed, young
