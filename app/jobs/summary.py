"""The summary of a bulk job: its counts by status, progress and delivery record; the body of the
job routes and of the end-of-job callback."""

from __future__ import annotations

from sqlalchemy.orm import Session

from app.schemas import CallbackDelivery, EnrollmentItemOut, EnrollmentJobOut
from indexer.serving.enrollment_jobs import job_counts, job_items
from indexer.store.schema import EnrollmentItem, EnrollmentJob


def item_summary(item: EnrollmentItem) -> EnrollmentItemOut:
    """One photo of a job: its status, error, target and image."""
    return EnrollmentItemOut(id=item.id, file_name=item.file_name, status=item.status, error=item.error,
                             tree_ref=item.tree_ref, surface_label=item.surface_label, surface_id=item.surface_id,
                             image_id=item.image_id)


def job_summary(session: Session, job: EnrollmentJob, *, with_items: bool = False) -> EnrollmentJobOut:
    """A job with its counts by status and progress, and (with `with_items`) every photo's outcome."""
    items = [item_summary(i) for i in job_items(session, job.id)] if with_items else None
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

