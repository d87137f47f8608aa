"""Bulk enrollment as one service: a request's photos are staged and its job committed
(`staging`), the worker enrolls them in the background (`worker`), the job's summary is POSTed to
its `callback_url` once it ends (`callbacks`), then the threshold is recalibrated from the gallery
when the job left the calibration stale (`recalibration`). Jobs survive a restart; a client can
list, cancel and retry them."""

from __future__ import annotations

from app.jobs.recalibration import RecalibrationWorker
from app.jobs.staging import BulkUpload, JobStaging, OnCommit
from app.jobs.summary import job_summary
from app.jobs.worker import EnrollmentWorker, IdentifierSource
from app.problems import not_found
from app.prometheus import Metrics
from app.schemas import EnrollmentJobOut
from app.settings import Settings
from indexer.serving.catalogue_queries import find_surface
from indexer.serving.enrollment_jobs import find_job
from indexer.store.database import Store


class BulkEnrollment:
    """What the bulk enrollment routes call: submit, cancel and retry jobs; started and stopped with
    the service."""

    def __init__(self, source: IdentifierSource, store: Store, settings: Settings, metrics: Metrics) -> None:
        self.store = store
        self.staging = JobStaging(store, settings)
        self.recalibration = RecalibrationWorker(source, store, settings)
        self.worker = EnrollmentWorker(source, store, settings, metrics,
                                       on_job_ended=self.recalibration.after_bulk_job)

    def recover(self) -> list[str]:
        """Resume or fail the jobs a previous process left unfinished (one note per job touched)."""
        return self.worker.recover()

    def start(self) -> None:
        self.worker.start()
        self.recalibration.start()

    def stop(self) -> None:
        self.worker.stop()
        self.recalibration.stop()

    @property
    def alive(self) -> bool:
        return self.worker.alive

    def submit(self, upload: BulkUpload, *, key_id: int | None, descriptor_model: str,
               on_commit: OnCommit | None = None) -> EnrollmentJobOut:
        """Stage the upload's photos, commit its job (with `on_commit`'s writes) and wake the
        worker; 404 for an unknown `surface_id` (checked before any photo is written)."""
        if upload.surface_id is not None:
            with self.store.sessionmaker() as session:
                if find_surface(session, upload.surface_id) is None:
                    raise not_found("surface", upload.surface_id)
        job = self.staging.stage_upload(upload, key_id=key_id, params={"descriptor_model": descriptor_model},
                                        on_commit=on_commit)
        self.worker.wake()
        return self.summary(job.id)

    def cancel(self, job_id: int) -> EnrollmentJobOut:
        """Cancel a queued or running job (the worker finishes the photo in hand); 404, or 409
        `job-ended`."""
        self.worker.cancel(job_id)
        return self.summary(job_id)

    def retry(self, job_id: int, *, key_id: int | None, on_commit: OnCommit | None = None) -> EnrollmentJobOut:
        """A new job over an ended job's failed and cancelled items (committed with `on_commit`'s
        writes), and wake the worker for it."""
        job = self.staging.stage_retry(job_id, key_id=key_id, on_commit=on_commit)
        self.worker.wake()
        return self.summary(job.id)

    def summary(self, job_id: int) -> EnrollmentJobOut:
        """The job's summary without its items (the body of the 202 and of the cancel)."""
        with self.store.sessionmaker() as session:
            return job_summary(session, find_job(session, job_id))
