"""Lookups and state changes of bulk enrollment jobs and their items (the photos themselves are
enrolled by the service's enrollment worker).

A job is `queued` → `running` → `done` | `failed` | `cancelled`; its items are `queued` →
`done` | `failed` | `cancelled`. Listings are keyset pages (after or before a row id): jobs newest
first, items in upload order.
"""

from __future__ import annotations

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from indexer.store.database import Store
from indexer.store.schema import EnrollmentItem, EnrollmentJob, utcnow

PENDING = ("queued", "running")
ENDED = ("done", "failed", "cancelled")
JOB_STATUSES = (*PENDING, *ENDED)
ITEM_STATUSES = ("queued", "done", "failed", "cancelled")
# Items a retry enrolls again (when their photo is still kept).
RETRYABLE = ("failed", "cancelled")
CANCELLED_ITEM = "cancelled before it was enrolled"


def find_job(session: Session, job_id: int) -> EnrollmentJob | None:
    return session.get(EnrollmentJob, job_id)


def job_counts(session: Session, job_id: int) -> dict[str, int]:
    """Items of a job by status."""
    rows = session.execute(select(EnrollmentItem.status, func.count()).where(EnrollmentItem.job_id == job_id)
                           .group_by(EnrollmentItem.status)).all()
    return {status: int(n) for status, n in rows}


def job_items(session: Session, job_id: int) -> list[EnrollmentItem]:
    """The items of a job, in upload order."""
    return list(session.scalars(select(EnrollmentItem).where(EnrollmentItem.job_id == job_id)
                                .order_by(EnrollmentItem.id)).all())


def list_jobs(session: Session, *, status: str | None, before_id: int | None, limit: int) -> list[EnrollmentJob]:
    """Up to `limit` jobs, newest first, with ids below `before_id` (the page after a cursor)."""
    query = select(EnrollmentJob)
    if status is not None:
        query = query.where(EnrollmentJob.status == status)
    if before_id is not None:
        query = query.where(EnrollmentJob.id < before_id)
    return list(session.scalars(query.order_by(EnrollmentJob.id.desc()).limit(limit)).all())


def list_items(session: Session, job_id: int, *, status: str | None, after_id: int | None,
               limit: int) -> list[EnrollmentItem]:
    """Up to `limit` items of a job in upload order, with ids above `after_id`."""
    query = select(EnrollmentItem).where(EnrollmentItem.job_id == job_id)
    if status is not None:
        query = query.where(EnrollmentItem.status == status)
    if after_id is not None:
        query = query.where(EnrollmentItem.id > after_id)
    return list(session.scalars(query.order_by(EnrollmentItem.id).limit(limit)).all())


def cancel_job(session: Session, job_id: int) -> bool:
    """Mark a queued or running job cancelled and its unprocessed items too (one statement each,
    so a photo the worker is enrolling right now still ends done). False when the job had ended."""
    changed = session.execute(update(EnrollmentJob).where(EnrollmentJob.id == job_id,
                                                          EnrollmentJob.status.in_(PENDING))
                              .values(status="cancelled", updated=utcnow())).rowcount
    if not changed:
        return False
    session.execute(update(EnrollmentItem).where(EnrollmentItem.job_id == job_id,
                                                 EnrollmentItem.status.in_(PENDING))
                    .values(status="cancelled", error=CANCELLED_ITEM, updated=utcnow()))
    return True


def claim_job(session: Session, job_id: int) -> bool:
    """Mark a queued job running; False when it was cancelled (or ended) meanwhile."""
    return bool(session.execute(update(EnrollmentJob).where(EnrollmentJob.id == job_id,
                                                            EnrollmentJob.status.in_(PENDING))
                                .values(status="running")).rowcount)


def job_status(session: Session, job_id: int) -> str | None:
    return session.scalar(select(EnrollmentJob.status).where(EnrollmentJob.id == job_id))


def retry_candidates(session: Session, job_id: int) -> list[EnrollmentItem]:
    """The failed and cancelled items of a job, in upload order (the caller keeps those whose photo
    is still on disk)."""
    return list(session.scalars(select(EnrollmentItem).where(EnrollmentItem.job_id == job_id,
                                                             EnrollmentItem.status.in_(RETRYABLE))
                                .order_by(EnrollmentItem.id)).all())


def jobs_with_callbacks_due(session: Session) -> list[int]:
    """Ended jobs with a callback URL whose delivery is not settled (delivered or given up)."""
    rows = session.execute(select(EnrollmentJob.id, EnrollmentJob.callback)
                           .where(EnrollmentJob.callback_url.is_not(None), EnrollmentJob.status.in_(ENDED))
                           .order_by(EnrollmentJob.id)).all()
    return [job_id for job_id, record in rows if not isinstance(record, dict) or record.get("state") == "pending"]


def active_job_count(store: Store) -> int:
    """Bulk enrollment jobs queued or running."""
    with store.sessionmaker() as session:
        return int(session.scalar(select(func.count()).select_from(EnrollmentJob)
                                  .where(EnrollmentJob.status.in_(PENDING))) or 0)
