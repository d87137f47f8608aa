"""The enrollment worker: one background thread that enrolls the photos of queued jobs, oldest job
first, through `Identifier.enroll_image(..., enrollment_item_id=...)`, which marks the item done in
the same transaction that inserts the image: an item is done ⇔ its image is enrolled.

A failing photo marks only its item failed, with the reason; its staged file is kept (for
`keep_failed_photos_hours`) so that a retry can enroll it again. A cancel marks the job and its
unprocessed items cancelled in one commit; the worker checks the job's status before each photo, so
it stops after the photo in hand. On start (`recover`), jobs left queued or running by a crash are
resumed from their pending items; an item whose staged file is gone is failed with that reason; when
no identifier can be opened (no vocabulary, model missing) the job is failed with the reason, never
silently dropped. Cancelled jobs stay cancelled; callbacks not yet settled are sent again.
"""

from __future__ import annotations

import logging
import shutil
import threading
import time
from datetime import timedelta
from typing import Protocol

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.jobs.callbacks import CallbackSender
from app.jobs.staging import remove_if_empty
from app.problems import JobEnded, not_found
from app.prometheus import Metrics
from app.settings import Settings
from indexer.core.imageio import ImageError, TooManyPixels, decode_image, photo_size
from indexer.core.naming import surface_to_tree_ref
from indexer.serving.admission import SignatureSlots
from indexer.serving.enrollment import NewSurface
from indexer.serving.enrollment_jobs import (
    ENDED,
    PENDING,
    cancel_job,
    claim_job,
    find_job,
    job_status,
    jobs_with_callbacks_due,
)
from indexer.serving.errors import DuplicateImage, InvalidRequest, NotFound, StorageFull
from indexer.serving.identifier import Identifier
from indexer.store.database import Store
from indexer.store.schema import EnrollmentItem, EnrollmentJob, Surface, utcnow

log = logging.getLogger("barkid.jobs")

# How often an idle worker removes the kept photos of jobs that ended longer ago than the setting.
PRUNE_EVERY_S = 600.0


class IdentifierSource(Protocol):
    """Where the worker gets the identifier: opened when it can be, else None and the reason."""

    @property
    def identifier_error(self) -> str | None: ...

    def try_identifier(self) -> Identifier | None: ...

    @property
    def signature_slots(self) -> SignatureSlots: ...



class EnrollmentWorker:
    """One background thread that enrolls the photos of queued jobs, oldest job first."""

    def __init__(self, source: IdentifierSource, store: Store, settings: Settings, metrics: Metrics) -> None:
        self.source = source
        self.store = store
        self.settings = settings
        self.metrics = metrics
        self.current_job: int | None = None  # the job being enrolled right now
        self.callbacks = CallbackSender(store, settings, busy=lambda job_id: self.current_job == job_id)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pruned = 0.0

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="barkid-enrollment", daemon=True)
        self._thread.start()
        self.callbacks.start()

    def stop(self, timeout: float = 30.0) -> None:
        """Ask the thread to stop after its current photo, and wait for it."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self.callbacks.stop()

    def wake(self) -> None:
        self._wake.set()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------ client actions
    def cancel(self, job_id: int) -> None:
        """Cancel a queued or running job (the photo in hand is finished); 404, or 409 `job-ended`."""
        with self.store.session() as session:
            job = find_job(session, job_id)
            if job is None:
                raise not_found("enrollment job", job_id)
            if not cancel_job(session, job_id):
                raise JobEnded(f"enrollment job {job_id} has already ended ({job.status}); nothing to cancel",
                               job_status=job.status)
        self.callbacks.notify(job_id)  # delivered once the worker is off the job

    # ------------------------------------------------------------------ recovery
    def recover(self) -> list[str]:
        """Resume or fail the jobs a previous process left unfinished; remove orphan uploads and the
        kept photos of jobs that ended long ago; queue the callbacks not yet settled.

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
            live = {(params or {}).get("staging") for params in session.scalars(select(EnrollmentJob.params)).all()}
        uploads = self.settings.uploads_dir
        if uploads.exists():
            data_dir = self.settings.data_dir.resolve()
            for folder in uploads.iterdir():
                if folder.is_dir() and folder.resolve().relative_to(data_dir).as_posix() not in live:
                    shutil.rmtree(folder, ignore_errors=True)  # a request that never got its 202
        pruned = self.prune_kept_photos()
        if pruned:
            notes.append(f"kept photos of {pruned} ended enrollment jobs removed")
        with self.store.sessionmaker() as session:
            due = jobs_with_callbacks_due(session)
        for job_id in due:
            self.callbacks.notify(job_id)
        if due:
            notes.append(f"{len(due)} enrollment job callbacks to deliver")
        for note in notes:
            log.info(note)
        return notes

    def prune_kept_photos(self) -> int:
        """Remove the upload folders of jobs that ended more than `keep_failed_photos_hours` ago
        (their failed and cancelled photos, kept for a retry). Returns how many were removed."""
        self._pruned = time.monotonic()
        cutoff = utcnow() - timedelta(hours=self.settings.keep_failed_photos_hours)
        with self.store.sessionmaker() as session:
            stagings = session.scalars(select(EnrollmentJob.params).where(
                EnrollmentJob.status.in_(ENDED), EnrollmentJob.updated < cutoff)).all()
        removed = 0
        for params in stagings:
            staging = (params or {}).get("staging")
            if staging and (folder := self.settings.data_dir / staging).is_dir():
                shutil.rmtree(folder, ignore_errors=True)
                removed += 1
        return removed

    # ------------------------------------------------------------------ processing
    def _run(self) -> None:
        poll = self.settings.job_poll_seconds
        while not self._stop.is_set():
            try:
                job_id = self._next_job()
                if job_id is None:
                    if time.monotonic() - self._pruned > PRUNE_EVERY_S:
                        self.prune_kept_photos()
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
        identifier = self.source.try_identifier()
        if identifier is None:  # wait for a model; the job stays queued
            self._stop.wait(self.settings.job_poll_seconds * 4)
            return
        self.current_job = job_id
        try:
            ended = self._enroll_job(identifier, job_id)
        finally:
            self.current_job = None
        if ended:
            self.callbacks.notify(job_id)

    def _enroll_job(self, identifier: Identifier, job_id: int) -> bool:
        """Enroll a job's pending items until done, cancelled or stopped; True when it ended."""
        store = self.store
        with store.session() as session:
            if not claim_job(session, job_id):  # cancelled since it was picked
                return True
            item_ids = list(session.scalars(select(EnrollmentItem.id).where(
                EnrollmentItem.job_id == job_id, EnrollmentItem.status.in_(PENDING)).order_by(EnrollmentItem.id)))
        try:
            with identifier.batch():
                for item_id in item_ids:
                    if self._stop.is_set():
                        return False  # resumed at the next start
                    if self._cancelled(job_id):
                        break
                    self._enroll_item(identifier, item_id)
        except StorageFull as exc:  # nothing of the photo was kept; retried once space is freed
            log.warning("enrollment job %s paused: %s", job_id, exc)
            with store.session() as session:
                job = session.get(EnrollmentJob, job_id)
                if job.status == "running":
                    job.status = "queued"
            self._stop.wait(self.settings.job_poll_seconds * 4)
            return False
        except Exception as exc:
            log.exception("enrollment job %s failed", job_id)
            with store.session() as session:
                job = session.get(EnrollmentJob, job_id)
                reason = f"job stopped by an internal error: {type(exc).__name__}: {exc}"
                for item in job.items:
                    if item.status in PENDING:
                        item.status, item.error = "failed", reason
                self._finish(session, job, reason)
            return True
        with store.session() as session:
            self._finish(session, session.get(EnrollmentJob, job_id))
        return True

    def _cancelled(self, job_id: int) -> bool:
        with self.store.sessionmaker() as session:
            return job_status(session, job_id) == "cancelled"

    def _enroll_item(self, identifier: Identifier, item_id: int) -> None:
        """Enroll one staged photo; its item ends done (with the image id) or failed (with why).
        The staged file is removed once the photo is enrolled, kept (for a retry) when it failed."""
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
                raise InvalidRequest("the uploaded file is missing")
            data = staged.read_bytes()
            if len(data) > settings.max_upload_bytes:
                raise InvalidRequest(f"file is larger than the {settings.max_upload_bytes} bytes allowed")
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
        except (ImageError, InvalidRequest, NotFound, ValueError) as exc:
            error = str(exc)
        except Exception as exc:  # one photo must not stop the job
            log.exception("enrolling %s failed", name)
            error = f"internal error: {type(exc).__name__}: {exc}"
        if error is not None:
            metrics.enroll_failures.labels(source="bulk").inc()
            with store.session() as session:
                item = session.get(EnrollmentItem, item_id)
                item.status, item.error = "failed", error
        elif staged is not None:
            staged.unlink(missing_ok=True)

    def _finish(self, session: Session, job: EnrollmentJob, reason: str | None = None) -> None:
        """Close a job: counts from its items; cancelled stays cancelled; failed with `reason`, or
        when every photo failed; else done. Its upload folder goes once no photo is kept in it."""
        # Write the row before reading its state (SQLite's write lock, PostgreSQL's row lock), so a
        # cancel committed meanwhile is seen here and kept, and none lands until this commits.
        session.execute(update(EnrollmentJob).where(EnrollmentJob.id == job.id).values(updated=utcnow()))
        session.refresh(job)
        counts: dict[str, int] = {}
        for item in job.items:
            counts[item.status] = counts.get(item.status, 0) + 1
        job.done, job.failed = counts.get("done", 0), counts.get("failed", 0)
        if job.status == "cancelled":
            pass
        elif reason is not None:
            job.status, job.error = "failed", reason
        elif job.total and job.failed == job.total:
            job.status, job.error = "failed", f"none of the {job.total} photos could be enrolled (see items)"
        else:
            job.status = "done"
        job.updated = utcnow()
        staging = (job.params or {}).get("staging")
        if staging:
            remove_if_empty(self.settings.data_dir / staging)
