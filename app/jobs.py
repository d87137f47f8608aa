"""Bulk enrollment jobs: uploaded photos are staged on disk, queued in the database, and enrolled
by one background thread. Jobs survive a restart.

Life of a job:

1. `stage_job` (in the request): every uploaded photo is written under
   `<data_dir>/uploads/job-<token>/` and fsynced; then one transaction inserts the job and one
   item per photo. Only after that commit is the request answered 202, so every acknowledged
   photo is on disk and in the database.
2. `EnrollmentWorker` picks queued/running jobs oldest first and enrolls their pending items one
   by one through `Identifier.enroll_image(..., enrollment_item_id=...)`, which marks the item done
   in the same transaction that inserts the image: an item is done ⇔ its image is enrolled.
   A failing photo marks only its item failed, with the reason.
3. On start (`recover`), jobs left queued or running by a crash are resumed from their pending
   items; an item whose staged file is gone is failed with that reason; when no identifier can be
   opened (no vocabulary, model missing) the job is failed with the reason, never silently dropped.
"""

from __future__ import annotations

import logging
import secrets
import shutil
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.metrics import Metrics
from app.settings import Settings
from indexer.core.naming import surface_to_tree_ref
from indexer.core.files import fsync_dir
from indexer.core.imageio import ImageError, TooManyPixels, decode_image, photo_size
from indexer.serving.admission import SignatureSlots
from indexer.serving.enrollment import NewSurface
from indexer.serving.enrollment_jobs import PENDING
from indexer.serving.errors import DuplicateImage, IdentifyError, NotFound, StorageFull
from indexer.serving.identifier import Identifier
from indexer.store.database import Store
from indexer.store.schema import EnrollmentItem, EnrollmentJob, Surface, utcnow

log = logging.getLogger("barkid.jobs")


class IdentifierSource(Protocol):
    """Where the worker gets the identifier: opened when it can be, else None and the reason."""

    @property
    def identifier_error(self) -> str | None: ...

    def try_identifier(self) -> Identifier | None: ...

    @property
    def signature_slots(self) -> SignatureSlots: ...


@dataclass(frozen=True)
class StagedPhoto:
    """A photo written under the job's upload folder, and where it should be enrolled."""

    file_name: str  # as uploaded (or its path inside the zip)
    path: Path  # absolute path of the staged copy
    tree_ref: str | None = None
    surface_label: str | None = None
    surface_id: int | None = None


def new_staging_dir(uploads_dir: Path) -> Path:
    """A fresh folder for one job's photos (`uploads/job-<random>`)."""
    uploads_dir.mkdir(parents=True, exist_ok=True)
    path = uploads_dir / f"job-{secrets.token_hex(8)}"
    path.mkdir()
    return path


def stage_job(store: Store, data_dir: Path, staging: Path, photos: list[StagedPhoto], *, key_id: int | None,
              params: dict[str, object]) -> EnrollmentJob:
    """Commit a queued job with one item per staged photo (after fsyncing the staging folder);
    paths are stored relative to `data_dir`."""
    fsync_dir(staging)
    fsync_dir(staging.parent)
    data_dir = data_dir.resolve()
    with store.session() as session:
        job = EnrollmentJob(status="queued", key_id=key_id, total=len(photos), params={**params,
                            "staging": staging.resolve().relative_to(data_dir).as_posix()})
        session.add(job)
        session.flush()
        for photo in photos:
            session.add(EnrollmentItem(
                job_id=job.id, file_name=photo.file_name[:1000], status="queued",
                staged_path=photo.path.resolve().relative_to(data_dir).as_posix(),
                tree_ref=photo.tree_ref, surface_label=photo.surface_label, surface_id=photo.surface_id))
    return job


class EnrollmentWorker:
    """One background thread that enrolls the photos of queued jobs, oldest job first."""

    def __init__(self, source: IdentifierSource, store: Store, settings: Settings, metrics: Metrics) -> None:
        self.source = source
        self.store = store
        self.settings = settings
        self.metrics = metrics
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="barkid-enrollment", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 30.0) -> None:
        """Ask the thread to stop after its current photo, and wait for it."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def wake(self) -> None:
        self._wake.set()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------ recovery
    def recover(self) -> list[str]:
        """Resume or fail the jobs a previous process left unfinished; remove orphan uploads.

        Returns one line per job touched (for the start-up log).
        """
        notes: list[str] = []
        identifier = self.source.try_identifier()
        with self.store.session() as session:
            jobs = session.scalars(select(EnrollmentJob).where(EnrollmentJob.status.in_(PENDING))
                                   .order_by(EnrollmentJob.id)).all()
            for job in jobs:
                pending = [i for i in job.items if i.status in PENDING]
                for item in pending:
                    if item.image_id is not None:  # enrolled just before the crash
                        item.status = "done"
                    elif item.staged_path is None or not (self.settings.data_dir / item.staged_path).exists():
                        item.status = "failed"
                        item.error = "the uploaded file was lost before it was enrolled (missing after restart)"
                    else:
                        item.status = "queued"
                left = sum(1 for i in pending if i.status == "queued")
                if identifier is None:
                    reason = f"cannot resume after restart: {self.source.identifier_error}"
                    for item in pending:
                        if item.status == "queued":
                            item.status, item.error = "failed", reason
                    self._finish(session, job, reason)
                    notes.append(f"enrollment job {job.id} failed: {reason}")
                elif left:
                    job.status = "queued"
                    job.params = {**(job.params or {}), "resumed": int((job.params or {}).get("resumed", 0)) + 1}
                    notes.append(f"enrollment job {job.id} resumed: {left} photos left")
                else:
                    self._finish(session, job)
                    notes.append(f"enrollment job {job.id} finished on restart")
            live = {(j.params or {}).get("staging") for j in session.scalars(
                select(EnrollmentJob).where(EnrollmentJob.status.in_(PENDING))).all()}
        uploads = self.settings.uploads_dir
        if uploads.exists():
            data_dir = self.settings.data_dir.resolve()
            for folder in uploads.iterdir():
                if folder.is_dir() and folder.resolve().relative_to(data_dir).as_posix() not in live:
                    shutil.rmtree(folder, ignore_errors=True)  # a request that never got its 202, or a finished job
        for note in notes:
            log.info(note)
        return notes

    # ------------------------------------------------------------------ processing
    def _run(self) -> None:
        poll = self.settings.job_poll_seconds
        while not self._stop.is_set():
            try:
                job_id = self._next_job()
                if job_id is None:
                    self._wake.wait(poll)
                    self._wake.clear()
                    continue
                self._process(job_id)
            except Exception:  # keep the worker alive; the job is marked failed in _process
                log.exception("enrollment worker error")
                self._stop.wait(poll)

    def _next_job(self) -> int | None:
        with self.store.sessionmaker() as session:
            return session.scalars(select(EnrollmentJob.id).where(EnrollmentJob.status.in_(PENDING))
                                   .order_by(EnrollmentJob.id).limit(1)).first()

    def _process(self, job_id: int) -> None:
        store = self.store
        identifier = self.source.try_identifier()
        if identifier is None:  # wait for a model; the job stays queued
            self._stop.wait(self.settings.job_poll_seconds * 4)
            return
        with store.session() as session:
            job = session.get(EnrollmentJob, job_id)
            job.status = "running"
            item_ids = [i.id for i in job.items if i.status in PENDING]
        try:
            with identifier.batch():
                for item_id in item_ids:
                    if self._stop.is_set():
                        return  # resumed at the next start
                    self._enroll_item(identifier, item_id)
        except StorageFull as exc:  # nothing of the photo was kept; retried once space is freed
            log.warning("enrollment job %s paused: %s", job_id, exc)
            with store.session() as session:
                session.get(EnrollmentJob, job_id).status = "queued"
            self._stop.wait(self.settings.job_poll_seconds * 4)
            return
        except Exception as exc:
            log.exception("enrollment job %s failed", job_id)
            with store.session() as session:
                job = session.get(EnrollmentJob, job_id)
                reason = f"job stopped by an internal error: {type(exc).__name__}: {exc}"
                for item in job.items:
                    if item.status in PENDING:
                        item.status, item.error = "failed", reason
                self._finish(session, job, reason)
            return
        with store.session() as session:
            self._finish(session, session.get(EnrollmentJob, job_id))

    def _enroll_item(self, identifier: Identifier, item_id: int) -> None:
        """Enroll one staged photo; its item ends done (with the image id) or failed (with why)."""
        store, settings, metrics = self.store, self.settings, self.metrics
        with store.sessionmaker() as session:
            item = session.get(EnrollmentItem, item_id)
            if item is None or item.status not in PENDING:
                return
            staged = settings.data_dir / item.staged_path if item.staged_path else None
            name, tree_ref, label, surface_id = item.file_name, item.tree_ref, item.surface_label, item.surface_id
        error: str | None = None
        try:
            if staged is None or not staged.exists():
                raise IdentifyError("the uploaded file is missing")
            data = staged.read_bytes()
            if len(data) > settings.max_upload_bytes:
                raise IdentifyError(f"file is larger than the {settings.max_upload_bytes} bytes allowed")
            image = decode_image(data, name=name, max_side=identifier.maker.conf.max_side)
            width, height = photo_size(image)
            if width * height > settings.max_pixels:
                raise TooManyPixels(f"{name}: too many pixels ({width}x{height})")
            # A new surface (and tree) is created in the transaction of its first photo.
            target = surface_id if surface_id is not None else NewSurface(
                label, tree_ref=tree_ref or surface_to_tree_ref(label), existing_ok=True)
            if surface_id is not None:
                with store.sessionmaker() as session:
                    if session.get(Surface, surface_id) is None:
                        raise NotFound(f"surface {surface_id} no longer exists")
            with self.source.signature_slots.hold_waiting(), metrics.enroll_seconds.time():
                identifier.enroll_image(target, data, name, image=image, enrollment_item_id=item_id)
            metrics.enrolled_images.labels(source="bulk").inc()
        except StorageFull:
            raise  # the item stays queued with its staged file; the job is retried (`_process`)
        except DuplicateImage as exc:
            with store.session() as session:
                item = session.get(EnrollmentItem, item_id)
                item.status, item.image_id = "done", exc.image_id
                item.error = f"already enrolled as image {exc.image_id}; skipped"
        except (ImageError, IdentifyError, NotFound, ValueError) as exc:
            error = str(exc)
        except Exception as exc:  # one photo must not stop the job
            log.exception("enrolling %s failed", name)
            error = f"internal error: {type(exc).__name__}: {exc}"
        if error is not None:
            metrics.enroll_failures.labels(source="bulk").inc()
            with store.session() as session:
                item = session.get(EnrollmentItem, item_id)
                item.status, item.error = "failed", error
        if staged is not None:
            staged.unlink(missing_ok=True)

    def _finish(self, session: Session, job: EnrollmentJob, reason: str | None = None) -> None:
        """Close a job: counts from its items; failed with `reason`, or when every photo failed."""
        counts: dict[str, int] = {}
        for item in job.items:
            counts[item.status] = counts.get(item.status, 0) + 1
        job.done, job.failed = counts.get("done", 0), counts.get("failed", 0)
        if reason is not None:
            job.status, job.error = "failed", reason
        elif job.total and job.failed == job.total:
            job.status, job.error = "failed", f"none of the {job.total} photos could be enrolled (see items)"
        else:
            job.status = "done"
        job.updated = utcnow()
        staging = (job.params or {}).get("staging")
        if staging:
            shutil.rmtree(self.settings.data_dir / staging, ignore_errors=True)
