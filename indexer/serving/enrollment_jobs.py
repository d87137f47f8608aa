"""Lookups and state changes of bulk enrollment jobs and their items (the photos themselves are
enrolled by the service's enrollment worker).

A job is `queued` → `running` → `done` | `failed` | `cancelled`; its items are `queued` →
`done` | `failed` | `cancelled`. One process at a time works a job: it holds the job's lease
(`lease_owner`, `lease_until`), renews it while it works, and gives it back when the job ends; a
lease left to run out (its process died) lets another process take the job over. An ended job's
callback is sent under the same lease, so one process sends it. Listings are keyset pages (after or before a row id): jobs newest
first, items in upload order.
"""

from __future__ import annotations

from datetime import timedelta

from sqlalchemy import func, or_, select, update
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


def _lease_free(now):
    """A job no process holds: never leased, released, or its lease run out."""
    return or_(EnrollmentJob.lease_owner.is_(None), EnrollmentJob.lease_until.is_(None),
               EnrollmentJob.lease_until < now)


def claim_job(session: Session, job_id: int, owner: str, lease_s: float, *,
              statuses: tuple[str, ...] = PENDING) -> str | None:
    """Take the lease of job `job_id` for `owner` (a queued or running job is marked running) when
    no live process holds it and its status is one of `statuses`. One compare-and-set UPDATE: of
    processes racing for a job, one wins (SQLite's one writer; PostgreSQL re-reads the row once the
    first commits). Returns the previous holder ('' when none), or None when not taken."""
    now = utcnow()
    previous = session.scalar(select(EnrollmentJob.lease_owner).where(EnrollmentJob.id == job_id))
    values = {"lease_owner": owner, "lease_until": now + timedelta(seconds=lease_s)}
    if statuses == PENDING:
        values["status"] = "running"
    taken = session.execute(update(EnrollmentJob).where(
        EnrollmentJob.id == job_id, EnrollmentJob.status.in_(statuses), _lease_free(now)).values(**values)).rowcount
    return (previous or "") if taken else None


def claim_next_job(session: Session, owner: str, lease_s: float) -> tuple[int, str] | None:
    """Lease the oldest queued or running job no live process holds: (job id, previous holder or
    ''), or None. On PostgreSQL the candidates are read ``FOR UPDATE SKIP LOCKED``, so processes
    looking at once take different jobs instead of queueing on one row."""
    now = utcnow()
    candidates = session.scalars(select(EnrollmentJob.id).where(
        EnrollmentJob.status.in_(PENDING), _lease_free(now)).order_by(EnrollmentJob.id).limit(4)
        .with_for_update(skip_locked=True)).all()
    for job_id in candidates:
        previous = claim_job(session, job_id, owner, lease_s)
        if previous is not None:
            return int(job_id), previous
    return None


def renew_lease(session: Session, job_id: int, owner: str, lease_s: float) -> bool:
    """Extend `owner`'s lease of a job (its heartbeat); False when it was lost to another process."""
    return bool(session.execute(update(EnrollmentJob).where(
        EnrollmentJob.id == job_id, EnrollmentJob.lease_owner == owner)
        .values(lease_until=utcnow() + timedelta(seconds=lease_s))).rowcount)


def release_lease(session: Session, job_id: int, owner: str) -> None:
    """Give a job's lease back (no-op when `owner` no longer holds it)."""
    session.execute(update(EnrollmentJob).where(EnrollmentJob.id == job_id, EnrollmentJob.lease_owner == owner)
                    .values(lease_owner=None, lease_until=None))


def holds_lease(session: Session, job_id: int, owner: str) -> bool:
    return session.scalar(select(EnrollmentJob.lease_owner).where(EnrollmentJob.id == job_id)) == owner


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
