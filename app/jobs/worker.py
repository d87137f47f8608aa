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

Several processes may share one database: each job is worked by the one holding its lease
(`indexer.serving.enrollment_jobs.claim_next_job`), renewed by a heartbeat thread every third of
`job_lease_seconds`; a process that loses the lease stops before its next photo, and a job whose
process died is taken over once its lease runs out. Recovery touches only jobs no live process holds.
"""

from __future__ import annotations

import logging
import shutil
import threading
import time
from collections.abc import Callable
from datetime import timedelta
from typing import Protocol

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.jobs.callbacks import CallbackSender
from app.jobs.staging import remove_if_empty, sweep_unnamed_uploads
from app.problems import JobEnded, not_found
from app.prometheus import Metrics
from app.settings import Settings
from indexer.core.channels import needs_colour, require_colour
from indexer.core.imageio import ImageError, TooManyPixels, decode_image, photo_size
from indexer.core.naming import surface_to_tree_ref
from indexer.serving.admission import SignatureSlots
from indexer.serving.enrollment import NewSurface
from indexer.serving.enrollment_jobs import (
    ENDED,
    PENDING,
    cancel_job,
    claim_job,
    claim_next_job,
    find_job,
    jobs_with_callbacks_due,
    release_lease,
    renew_lease,
)
from indexer.serving.errors import DuplicateImage, InvalidRequest, NotFound, StorageFull
from indexer.serving.identifier import Identifier
from indexer.serving.leases import holder_gone_here, process_name
from indexer.serving.photo_files import sweep_orphans
from indexer.store.database import Store
from indexer.store.schema import EnrollmentItem, EnrollmentJob, Surface, utcnow

log = logging.getLogger("barkid.jobs")

# How often an idle worker removes the kept photos of jobs that ended longer ago than the setting.
PRUNE_EVERY_S = 600.0
# How often an idle worker removes the photo files no row references (older than `orphan_grace_s`).
ORPHANS_EVERY_S = 3600.0
# How often an idle worker looks for callbacks left unsent (by a process that died, for one).
CALLBACKS_EVERY_S = 30.0


class IdentifierSource(Protocol):
    """Where the worker gets the identifier: opened when it can be, else None and the reason."""

    @property
    def identifier_error(self) -> str | None: ...

    def try_identifier(self) -> Identifier | None: ...

    @property
    def signature_slots(self) -> SignatureSlots: ...



class EnrollmentWorker:
    """One background thread that enrolls the photos of queued jobs, oldest job first."""

    def __init__(self, source: IdentifierSource, store: Store, settings: Settings, metrics: Metrics,
                 on_job_ended: Callable[[int], None] | None = None) -> None:
        self.source = source
        self.on_job_ended = on_job_ended  # called with the job's id once it ended here (the recalibration's check)
        self.store = store
        self.settings = settings
        self.metrics = metrics
        self.current_job: int | None = None  # the job being enrolled right now
        self.owner = process_name()
        self.lease_s = settings.job_lease_seconds
        self.callbacks = CallbackSender(store, settings, owner=self.owner)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._heartbeat_thread: threading.Thread | None = None
        self._pruned = 0.0
        self._orphans_swept = time.monotonic()  # the start-up sweep has just run
        self._callbacks_polled = time.monotonic()

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="barkid-enrollment", daemon=True)
        self._thread.start()
        self._heartbeat_thread = threading.Thread(target=self._heartbeat, name="barkid-job-lease", daemon=True)
        self._heartbeat_thread.start()
        self.callbacks.start()

    def stop(self, timeout: float = 30.0) -> None:
        """Ask the thread to stop after its current photo, and wait for it."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
        if self._heartbeat_thread is not None:
            self._heartbeat_thread.join(timeout)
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
        with self.store.sessionmaker() as session:
            job_ids = session.scalars(select(EnrollmentJob.id).where(EnrollmentJob.status.in_(PENDING))
                                      .order_by(EnrollmentJob.id)).all()
        for job_id in job_ids:
            self._expire_if_dead_here(job_id)
            note = self._recover_job(job_id, identifier)
            if note is not None:
                notes.append(note)
        self.sweep_unnamed_uploads()
        pruned = self.prune_kept_photos()
        if pruned:
            notes.append(f"kept photos of {pruned} ended enrollment jobs removed")
        with self.store.sessionmaker() as session:
            due = jobs_with_callbacks_due(session)
        for job_id in due:
            self.callbacks.notify(job_id, at_once=True)
        if due:
            notes.append(f"{len(due)} enrollment job callbacks to deliver")
        for note in notes:
            log.info(note)
        return notes

    def _expire_if_dead_here(self, job_id: int) -> None:
        """End at once the lease of a job held by a process of this host that no longer runs (a
        restart after a crash need not wait for the lease to run out). A pid now reused by
        another process counts as alive: the lease then runs out as usual."""
        with self.store.session() as session:
            owner = session.scalar(select(EnrollmentJob.lease_owner).where(EnrollmentJob.id == job_id))
            if not holder_gone_here(owner):
                return
            session.execute(update(EnrollmentJob).where(EnrollmentJob.id == job_id, EnrollmentJob.lease_owner == owner)
                            .values(lease_until=None))
            log.info("enrollment job %s: its process %s has ended; lease freed", job_id, owner)

    def _recover_job(self, job_id: int, identifier: Identifier | None) -> str | None:
        """Resume or fail one unfinished job no live process holds (its lease taken for the
        change); None when another process holds it."""
        with self.store.session() as session:
            if claim_job(session, job_id, self.owner, self.lease_s) is None:
                return None  # worked by a live process, or ended meanwhile
            job = session.get(EnrollmentJob, job_id)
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
                return f"enrollment job {job.id} failed: {reason}"
            if left:
                job.status, job.lease_owner, job.lease_until = "queued", None, None
                job.params = {**(job.params or {}), "resumed": int((job.params or {}).get("resumed", 0)) + 1}
                return f"enrollment job {job.id} resumed: {left} photos left"
            self._finish(session, job)
            return f"enrollment job {job.id} finished on restart"

    def sweep_unnamed_uploads(self) -> int:
        """Remove the upload folders no job names and nothing touched for `orphan_grace_s` (a
        request that never got its 202; a younger one may be another process's upload in progress)."""
        with self.store.sessionmaker() as session:
            named = [(params or {}).get("staging") for params in session.scalars(select(EnrollmentJob.params)).all()]
        removed, young = sweep_unnamed_uploads(self.settings.uploads_dir, self.settings.data_dir, named,
                                               grace_s=self.settings.orphan_grace_s)
        if removed or young:
            log.info("upload folders no job names: %d removed, %d younger than %g s kept", removed, young,
                     self.settings.orphan_grace_s)
        return removed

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
                    self._idle_chores()
                    self._wake.wait(poll)
                    self._wake.clear()
                    continue
                self._process(job_id)
            except Exception:  # keep the worker alive; the job is marked failed in _process
                log.exception("enrollment worker error")
                self._stop.wait(poll)

    def _idle_chores(self) -> None:
        now = time.monotonic()
        if now - self._pruned > PRUNE_EVERY_S:
            self.prune_kept_photos()
            self.sweep_unnamed_uploads()
        if now - self._orphans_swept > ORPHANS_EVERY_S:
            self._orphans_swept = now
            sweep_orphans(self.store, grace_s=self.settings.orphan_grace_s)
        if now - self._callbacks_polled > CALLBACKS_EVERY_S:
            self._callbacks_polled = now
            with self.store.sessionmaker() as session:
                due = jobs_with_callbacks_due(session)
            for job_id in due:
                self.callbacks.notify(job_id)

    def _next_job(self) -> int | None:
        """Lease the oldest job no live process holds; its id, or None."""
        with self.store.session() as session:
            claimed = claim_next_job(session, self.owner, self.lease_s)
        if claimed is None:
            return None
        job_id, previous = claimed
        if previous:
            log.warning("enrollment job %s taken over from %s, whose lease ran out", job_id, previous)
            with self.store.session() as session:
                job = session.get(EnrollmentJob, job_id)
                job.params = {**(job.params or {}), "taken_over": int((job.params or {}).get("taken_over", 0)) + 1}
        return job_id

    def _heartbeat(self) -> None:
        """Renew the lease of the job in hand every third of `job_lease_seconds`."""
        while not self._stop.wait(self.lease_s / 3):
            job_id = self.current_job
            if job_id is None:
                continue
            try:
                with self.store.session() as session:
                    if not renew_lease(session, job_id, self.owner, self.lease_s):
                        log.warning("enrollment job %s: lease lost to another process", job_id)
            except Exception:  # a database hiccup: the next beat tries again
                log.exception("renewing the lease of enrollment job %s", job_id)

    def _give_back(self, job_id: int) -> None:
        """Put a job this process holds back in the queue (stopping, paused, no model)."""
        with self.store.session() as session:
            session.execute(update(EnrollmentJob).where(
                EnrollmentJob.id == job_id, EnrollmentJob.lease_owner == self.owner,
                EnrollmentJob.status == "running").values(status="queued"))
            release_lease(session, job_id, self.owner)

    def _process(self, job_id: int) -> None:
        identifier = self.source.try_identifier()
        if identifier is None:  # wait for a model; the job stays queued
            self._give_back(job_id)
            self._stop.wait(self.settings.job_poll_seconds * 4)
            return
        self.current_job = job_id
        try:
            ended = self._enroll_job(identifier, job_id)
        finally:
            self.current_job = None
        if ended:
            self.callbacks.notify(job_id)
            if self.on_job_ended is not None:
                try:
                    self.on_job_ended(job_id)
                except Exception:  # the job is done whatever its follow-up does
                    log.exception("after enrollment job %s", job_id)

    def _enroll_job(self, identifier: Identifier, job_id: int) -> bool:
        """Enroll a job's pending items until done, cancelled or stopped; True when it ended."""
        store = self.store
        with store.sessionmaker() as session:
            item_ids = list(session.scalars(select(EnrollmentItem.id).where(
                EnrollmentItem.job_id == job_id, EnrollmentItem.status.in_(PENDING)).order_by(EnrollmentItem.id)))
        try:
            with identifier.batch():
                for item_id in item_ids:
                    if self._stop.is_set():
                        self._give_back(job_id)
                        return False  # resumed by this or another process
                    state = self._job_state(job_id)
                    if state == "lost":
                        return False  # another process works it now
                    if state == "cancelled":
                        break
                    self._enroll_item(identifier, item_id)
        except StorageFull as exc:  # nothing of the photo was kept; retried once space is freed
            log.warning("enrollment job %s paused: %s", job_id, exc)
            self._give_back(job_id)
            self._stop.wait(self.settings.job_poll_seconds * 4)
            return False
        except Exception as exc:
            log.exception("enrollment job %s failed", job_id)
            with store.session() as session:
                job = session.get(EnrollmentJob, job_id)
                reason = f"job stopped by an internal error: {type(exc).__name__}: {exc}"
                return self._finish(session, job, reason, fail_pending=True)
        with store.session() as session:
            return self._finish(session, session.get(EnrollmentJob, job_id))

    def _job_state(self, job_id: int) -> str:
        """'lost' when another process holds the job's lease, else its status."""
        with self.store.sessionmaker() as session:
            status, owner = session.execute(select(EnrollmentJob.status, EnrollmentJob.lease_owner)
                                            .where(EnrollmentJob.id == job_id)).one()
        return "lost" if owner != self.owner else status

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
        slots = self.source.signature_slots
        try:
            if staged is None or not staged.exists():
                raise InvalidRequest("the uploaded file is missing")
            # A new surface (and tree) is created in the transaction of its first photo.
            target = surface_id if surface_id is not None else NewSurface(
                label, tree_ref=tree_ref or surface_to_tree_ref(label), existing_ok=True)
            if surface_id is not None:
                with store.sessionmaker() as session:
                    if session.get(Surface, surface_id) is None:
                        raise NotFound(f"surface {surface_id} no longer exists")
            # The slot before the photo is read: its decode's memory is inside the bound too.
            with slots.hold_waiting():
                data = staged.read_bytes()
                if len(data) > settings.max_upload_bytes:
                    raise InvalidRequest(f"file is larger than the {settings.max_upload_bytes} bytes allowed")
                with slots.decoding():
                    conf = identifier.maker.conf
                    image = decode_image(data, name=name, max_side=conf.max_side, grey=not needs_colour(conf.channel))
                    if needs_colour(conf.channel):
                        require_colour(image, name)
                width, height = photo_size(image)
                if width * height > settings.max_pixels:
                    raise TooManyPixels(f"{name}: too many pixels ({width}x{height})")
                with metrics.enroll_seconds.time():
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

    def _finish(self, session: Session, job: EnrollmentJob, reason: str | None = None, *,
                fail_pending: bool = False) -> bool:
        """Close a job this process holds the lease of, and give the lease back: counts from its
        items; cancelled stays cancelled; failed with `reason`, or when every photo failed; else
        done (with `fail_pending`, its unprocessed items fail with `reason` first). Its upload folder goes
        once no photo is kept in it. False, changing nothing, when the lease was lost."""
        # Write the row before reading its state (SQLite's write lock, PostgreSQL's row lock), so a
        # cancel committed meanwhile is seen here and kept, and none lands until this commits.
        if not session.execute(update(EnrollmentJob).where(
                EnrollmentJob.id == job.id, EnrollmentJob.lease_owner == self.owner).values(updated=utcnow())).rowcount:
            return False
        session.refresh(job)
        if fail_pending:
            for item in job.items:
                if item.status in PENDING:
                    item.status, item.error = "failed", reason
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
        job.lease_owner, job.lease_until = None, None
        staging = (job.params or {}).get("staging")
        if staging:
            remove_if_empty(self.settings.data_dir / staging)
        return True
