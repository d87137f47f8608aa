"""Bulk enrollment jobs: uploaded photos are staged on disk, queued in the database, and enrolled
by one background thread. Jobs survive a restart; a client can list, cancel and retry them, and be
called back when one ends.

Life of a job:

1. `stage_job` (in the request): every uploaded photo is written under
   `<data_dir>/uploads/job-<token>/` and fsynced; then one transaction inserts the job and one
   item per photo. Only after that commit is the request answered 202, so every acknowledged
   photo is on disk and in the database.
2. `EnrollmentWorker` picks queued/running jobs oldest first and enrolls their pending items one
   by one through `Identifier.enroll_image(..., enrollment_item_id=...)`, which marks the item done
   in the same transaction that inserts the image: an item is done ⇔ its image is enrolled.
   A failing photo marks only its item failed, with the reason; its staged file is kept (for
   `keep_failed_photos_hours`) so that a retry can enroll it again.
3. A cancel (`cancel_job`) marks the job and its unprocessed items cancelled in one commit; the
   worker checks the job's status before each photo, so it stops after the photo in hand.
4. A retry (`stage_retry`) is a new job over the failed and cancelled items whose photos are still
   kept: each photo is hard-linked into the new job's folder, the job committed, then the old link
   removed, so a crash at any point leaves the photo in one job or the other.
5. When a job with a `callback_url` ends, `CallbackSender` (its own thread: the worker never waits
   on a client's server) POSTs the job summary, retrying with backoff, and keeps a delivery record
   on the job (`callback`).
6. On start (`recover`), jobs left queued or running by a crash are resumed from their pending
   items; an item whose staged file is gone is failed with that reason; when no identifier can be
   opened (no vocabulary, model missing) the job is failed with the reason, never silently dropped.
   Cancelled jobs stay cancelled; callbacks not yet settled are sent again.
"""

from __future__ import annotations

import heapq
import logging
import os
import secrets
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any, Protocol

import httpx
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.problems import BadRequest, JobEnded, JobNotEnded, NothingToRetry, not_found
from app.prometheus import Metrics
from app.schemas import CallbackDelivery, EnrollmentJobOut
from app.settings import Settings
from indexer.core.files import fsync_dir, write_durable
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
    job_counts,
    job_status,
    jobs_with_callbacks_due,
    retry_candidates,
)
from indexer.serving.errors import DuplicateImage, IdentifyError, NotFound, StorageFull
from indexer.serving.identifier import Identifier
from indexer.store.database import Store
from indexer.store.schema import EnrollmentItem, EnrollmentJob, Surface, utcnow

log = logging.getLogger("barkid.jobs")

# A callback URL: http or https, no spaces or control characters (the rest is checked by `checked_callback_url`).
CALLBACK_URL_PATTERN = r"^[hH][tT][tT][pP][sS]?://[^\s\x00-\x1f\x7f]+$"
MAX_CALLBACK_URL = 2000
# How often an idle worker removes the kept photos of jobs that ended longer ago than the setting.
PRUNE_EVERY_S = 600.0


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


def checked_callback_url(url: str | None) -> str | None:
    """`url` when it is an absolute http(s) URL with a host that httpx can send to; 400 otherwise
    (checked before any photo is read)."""
    if url is None:
        return None
    try:
        parsed = httpx.URL(url)
        ok = (parsed.scheme in ("http", "https") and bool(parsed.host) and len(url) <= MAX_CALLBACK_URL
              and (parsed.port is None or 1 <= parsed.port <= 65535))
    except Exception:  # httpx.InvalidURL and the errors of odd ports or hosts
        ok = False
    if not ok:
        raise BadRequest(f"callback_url {url[:200]!r} is not an absolute http:// or https:// URL with a host")
    return url


def new_staging_dir(uploads_dir: Path) -> Path:
    """A fresh folder for one job's photos (`uploads/job-<random>`)."""
    uploads_dir.mkdir(parents=True, exist_ok=True)
    path = uploads_dir / f"job-{secrets.token_hex(8)}"
    path.mkdir()
    return path


def stage_job(store: Store, data_dir: Path, staging: Path, photos: list[StagedPhoto], *, key_id: int | None,
              params: dict[str, object], callback_url: str | None = None,
              retry_of: int | None = None) -> EnrollmentJob:
    """Commit a queued job with one item per staged photo (after fsyncing the staging folder);
    paths are stored relative to `data_dir`. With `callback_url`, its delivery starts pending."""
    fsync_dir(staging)
    fsync_dir(staging.parent)
    data_dir = data_dir.resolve()
    with store.session() as session:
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
    return job


def _link_durably(old: Path, new: Path) -> None:
    """`new` names the bytes of `old` (a hard link; a durable copy where links are refused)."""
    try:
        os.link(old, new)
    except FileNotFoundError:
        raise
    except OSError:
        with open(old, "rb") as source:
            write_durable(new, source)


def stage_retry(store: Store, settings: Settings, job_id: int, *, key_id: int | None) -> EnrollmentJob:
    """A new queued job over the failed and cancelled items of an ended job whose photos are kept.

    Each photo is hard-linked into the new job's folder, the job committed, then the old name
    removed (so the original items can be retried only once). The new job has the original's
    targets, descriptor model and callback URL, and `retry_of` = `job_id`. 404 unknown job,
    409 `job-not-ended` while it is queued or running, 409 `nothing-to-retry`.
    """
    data_dir = settings.data_dir
    with store.sessionmaker() as session:
        job = find_job(session, job_id)
        if job is None:
            raise not_found("enrollment job", job_id)
        if job.status in PENDING:
            raise JobNotEnded(f"enrollment job {job_id} is {job.status}; retry it once it has ended "
                              "(or cancel it first)", job_status=job.status)
        candidates = [(i.file_name, i.staged_path, i.tree_ref, i.surface_label, i.surface_id)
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
    try:
        photos: list[StagedPhoto] = []
        for file_name, staged_path, tree_ref, label, surface_id in kept:
            old = data_dir / staged_path
            new = staging / old.name
            try:
                _link_durably(old, new)
            except FileNotFoundError:  # removed meanwhile (a concurrent retry, or pruned)
                continue
            old_paths.append(old)
            photos.append(StagedPhoto(file_name, new, tree_ref, label, surface_id))
        if not photos:
            raise NothingToRetry(f"enrollment job {job_id} has nothing to retry: its photos were just taken "
                                 "by another retry or removed", job_status=status)
        new_job = stage_job(store, data_dir, staging, photos, key_id=key_id, params=params,
                            callback_url=callback_url, retry_of=job_id)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    for old in old_paths:
        old.unlink(missing_ok=True)
    if old_paths:
        remove_if_empty(old_paths[0].parent)
    return new_job


def remove_if_empty(folder: Path) -> None:
    """Remove a job's upload folder once it holds no photo."""
    try:
        if folder.is_dir() and not any(p.is_file() for p in folder.iterdir()):
            shutil.rmtree(folder, ignore_errors=True)
    except OSError:
        pass


def job_summary(session: Session, job: EnrollmentJob, items: list | None = None) -> EnrollmentJobOut:
    """A job with its counts by status and progress (and `items` when given): the body of the job
    routes and of the end-of-job callback."""
    counts = job_counts(session, job.id)
    done, failed, cancelled = counts.get("done", 0), counts.get("failed", 0), counts.get("cancelled", 0)
    total = job.total or sum(counts.values())
    processed = done + failed + cancelled
    record = job.callback if isinstance(job.callback, dict) else None
    return EnrollmentJobOut(id=job.id, status=job.status, total=total, done=done, failed=failed,
                            cancelled=cancelled, pending=total - processed,
                            progress=round(processed / total, 4) if total else 1.0, error=job.error,
                            created=job.created, updated=job.updated, retry_of=job.retry_of,
                            callback_url=job.callback_url,
                            callback=CallbackDelivery(**record) if record is not None else None, items=items)


# ---------------------------------------------------------------------------------------- callbacks


def new_delivery() -> dict[str, Any]:
    """The delivery record of a callback not tried yet."""
    return {"state": "pending", "attempts": 0, "last_status": None, "last_error": None, "delivered_at": None}


class CallbackSender:
    """One thread that POSTs the summary of each ended job to its `callback_url`.

    Deliveries are tried `callback_attempts` times, waiting `callback_backoff_s`, then twice as long
    before each further try; a 2xx answer settles it. Every try is written to the job's delivery
    record, so a restart sends the unsettled ones again (`EnrollmentWorker.recover`). `busy(job_id)`
    says the worker is still on that job (its summary would not be final yet).
    """

    def __init__(self, store: Store, settings: Settings, busy: Callable[[int], bool]) -> None:
        self.store = store
        self.settings = settings
        self.busy = busy
        self._due: list[tuple[float, int]] = []  # (time.monotonic() when due, job id), a heap
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="barkid-callbacks", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def notify(self, job_id: int, delay_s: float = 0.0) -> None:
        """Deliver the callback of `job_id` (if it has one and has ended) after `delay_s`."""
        with self._lock:
            heapq.heappush(self._due, (time.monotonic() + delay_s, job_id))
        self._wake.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                now = time.monotonic()
                ready = self._due[0][1] if self._due and self._due[0][0] <= now else None
                if ready is not None:
                    heapq.heappop(self._due)
                wait = None if ready is not None else (self._due[0][0] - now if self._due else 60.0)
            if ready is None:
                self._wake.wait(wait)
                self._wake.clear()
                continue
            try:
                again = self._deliver(ready)
            except Exception:  # a database hiccup: try again later, never end the thread
                log.exception("callback of enrollment job %s", ready)
                again = self.settings.callback_backoff_s
            if again is not None:
                self.notify(ready, again)

    def _deliver(self, job_id: int) -> float | None:
        """One try; the delay before the next one, or None when settled (or nothing to send)."""
        if self.busy(job_id):
            return 0.2
        with self.store.sessionmaker() as session:
            job = find_job(session, job_id)
            if job is None or job.callback_url is None or job.status not in ENDED:
                return None
            record = dict(job.callback) if isinstance(job.callback, dict) else new_delivery()
            if record.get("state") != "pending":
                return None
            url = job.callback_url
            body = job_summary(session, job).model_dump(mode="json")
        status: int | None = None
        error: str | None = None
        try:
            with httpx.Client(timeout=self.settings.callback_timeout_s, follow_redirects=False,
                              trust_env=False) as client:
                answer = client.post(url, json=body, headers={"User-Agent": "barkid"})
            status = answer.status_code
            if not 200 <= status < 300:
                error = f"answered {status}"
        except Exception as exc:  # unreachable, refused, timed out, a URL httpx cannot use
            error = f"{type(exc).__name__}: {exc}"[:500]
        record["attempts"] = int(record.get("attempts") or 0) + 1
        record["last_status"], record["last_error"] = status, error
        if error is None:
            record["state"], record["delivered_at"] = "delivered", utcnow().isoformat()
        elif record["attempts"] >= self.settings.callback_attempts:
            record["state"] = "failed"
        with self.store.session() as session:
            job = find_job(session, job_id)
            if job is not None:
                job.callback = record
        if record["state"] == "delivered":
            log.info("enrollment job %s: callback delivered (%s)", job_id, status)
            return None
        if record["state"] == "failed":
            log.warning("enrollment job %s: callback given up after %s tries: %s", job_id, record["attempts"], error)
            return None
        return self.settings.callback_backoff_s * 2 ** (record["attempts"] - 1)


# ---------------------------------------------------------------------------------------- worker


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
