"""The rows of threshold recalibrations (`recalibration` computes them): one active at a time
per database, worked by the one process holding its lease.

A recalibration is ``queued`` → ``running`` → ``done`` | ``failed``. Its lease (``lease_owner``,
``lease_until``) works as a bulk job's (`enrollment_jobs`): taken by one compare-and-set UPDATE,
renewed by the worker's heartbeat, free again when it runs out, so a recalibration whose process
died is taken over and run again. ``active`` (1 while queued or running, NULL after) is unique:
a second request while one is active fails its INSERT on SQLite and PostgreSQL alike
(`RecalibrationRunning`), however many processes ask at once.
"""

from __future__ import annotations

from datetime import timedelta
from typing import Any

from sqlalchemy import or_, select, update
from sqlalchemy.exc import IntegrityError

from indexer.store.database import Store
from indexer.store.schema import RecalibrationRecord, utcnow

ACTIVE = ("queued", "running")
ENDED = ("done", "failed")


class RecalibrationRunning(ValueError):
    """A recalibration asked for while one is queued or running."""


def as_dict(row: RecalibrationRecord) -> dict[str, Any]:
    """What GET /v1/admin/recalibrate and /readyz show of a row (times as ISO 8601)."""
    def iso(value):
        return None if value is None else value.isoformat(timespec="seconds")

    return {"id": row.id, "status": row.status, "trigger": row.trigger, "sample": row.sample, "done": row.done,
            "result": row.result, "error": row.error, "created": iso(row.created), "started": iso(row.started),
            "finished": iso(row.finished)}


def request_recalibration(store: Store, trigger: str, sample: int) -> dict[str, Any]:
    """Queue a recalibration of `sample` photos (`trigger`: who asked); RecalibrationRunning when
    one is queued or running (the unique ``active`` refuses the row)."""
    try:
        with store.session() as session:
            row = RecalibrationRecord(status="queued", active=1, trigger=trigger[:200], sample=int(sample), done=0)
            session.add(row)
            session.flush()
            return as_dict(row)
    except IntegrityError:
        current = latest_recalibration(store)
        raise RecalibrationRunning(
            f"recalibration {current['id'] if current else '?'} is already "
            f"{current['status'] if current else 'active'}") from None


def latest_recalibration(store: Store) -> dict[str, Any] | None:
    """The newest recalibration row, or None."""
    with store.sessionmaker() as session:
        row = session.scalars(select(RecalibrationRecord).order_by(RecalibrationRecord.id.desc()).limit(1)).first()
        return None if row is None else as_dict(row)


def last_finished(store: Store) -> dict[str, Any] | None:
    """The newest recalibration that ended done, or None."""
    with store.sessionmaker() as session:
        row = session.scalars(select(RecalibrationRecord).where(RecalibrationRecord.status == "done")
                              .order_by(RecalibrationRecord.id.desc()).limit(1)).first()
        return None if row is None else as_dict(row)


def claim_recalibration(store: Store, owner: str, lease_s: float) -> tuple[int, int] | None:
    """Lease the active recalibration when no live process holds it (marked running): (its id,
    its sample), or None. One compare-and-set UPDATE: of processes racing, one wins."""
    now = utcnow()
    free = or_(RecalibrationRecord.lease_owner.is_(None), RecalibrationRecord.lease_until.is_(None),
               RecalibrationRecord.lease_until < now)
    with store.session() as session:
        row = session.execute(select(RecalibrationRecord.id, RecalibrationRecord.sample).where(
            RecalibrationRecord.active == 1, free)).first()
        if row is None:
            return None
        taken = session.execute(update(RecalibrationRecord).where(RecalibrationRecord.id == row.id,
                                                                  RecalibrationRecord.active == 1, free)
                                .values(status="running", lease_owner=owner, done=0, started=now,
                                        lease_until=now + timedelta(seconds=lease_s))).rowcount
        return (int(row.id), int(row.sample)) if taken else None


def _held(recalibration_id: int, owner: str):
    return (RecalibrationRecord.id == recalibration_id, RecalibrationRecord.lease_owner == owner,
            RecalibrationRecord.active == 1)


def renew_recalibration(store: Store, recalibration_id: int, owner: str, lease_s: float,
                        done: int | None = None) -> bool:
    """Extend `owner`'s lease (and record `done` photos scored); False when it was lost."""
    values: dict[str, Any] = {"lease_until": utcnow() + timedelta(seconds=lease_s)}
    if done is not None:
        values["done"] = int(done)
    with store.session() as session:
        return bool(session.execute(update(RecalibrationRecord).where(*_held(recalibration_id, owner))
                                    .values(**values)).rowcount)


def release_recalibration(store: Store, recalibration_id: int, owner: str) -> None:
    """Give the lease back, the row still queued (a process stopping, no model to score with)."""
    with store.session() as session:
        session.execute(update(RecalibrationRecord).where(*_held(recalibration_id, owner))
                        .values(status="queued", lease_owner=None, lease_until=None))


def finish_recalibration(store: Store, recalibration_id: int, owner: str, *, result: dict[str, Any] | None = None,
                         error: str | None = None) -> bool:
    """End the recalibration `owner` holds: done with `result`, or failed with `error`; False,
    changing nothing, when the lease was lost."""
    values: dict[str, Any] = {"status": "failed" if error is not None else "done", "active": None, "error": error,
                              "result": result, "finished": utcnow(), "lease_owner": None, "lease_until": None}
    if result is not None:
        values["done"] = int(result.get("sample", 0))
    with store.session() as session:
        return bool(session.execute(update(RecalibrationRecord).where(*_held(recalibration_id, owner))
                                    .values(**values)).rowcount)
