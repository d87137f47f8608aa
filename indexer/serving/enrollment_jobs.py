"""Read-only lookups of bulk enrollment jobs and their items (the jobs themselves are run by the
service's enrollment worker)."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from indexer.store.database import Store
from indexer.store.schema import EnrollmentItem, EnrollmentJob

PENDING = ("queued", "running")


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


def active_job_count(store: Store) -> int:
    """Bulk enrollment jobs queued or running."""
    with store.sessionmaker() as session:
        return int(session.scalar(select(func.count()).select_from(EnrollmentJob)
                                  .where(EnrollmentJob.status.in_(PENDING))) or 0)
