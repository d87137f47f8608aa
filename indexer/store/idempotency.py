"""Stored answers of requests sent with an `Idempotency-Key`, so that a retried write is answered
from the first attempt instead of being carried out again.

A key belongs to one API key (`key_id`). `claim` runs in its own committed transaction before the
write: it records the request's fingerprint as `in_flight` (or finds the key's record); `complete`
stores the answer before it is sent, `release` forgets the key when the request produced no answer
worth replaying (a 5xx, a crash). A write can store its answer in its own transaction
(`record_answer`, undone by `forget_answer` in a compensating one): then no instant lies between
its commit and its answer's, and a retry after any crash replays it or carries it out anew. An `in_flight` record past `locked_until` is the trace of a
process that died mid-request: the next request with that key takes it over. Expired records are
deleted lazily, a few at a time, by `claim`.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from indexer.store.database import Store
from indexer.store.keys import as_utc
from indexer.store.schema import IdempotencyRecord, utcnow

IN_FLIGHT = "in_flight"
DONE = "done"
# Expired records deleted per claim: the purge never makes one request slow.
PURGE_BATCH = 100
# The Retry-After of a key in flight: a write takes seconds, not the whole lease.
IN_FLIGHT_RETRY_AFTER_S = 2


@dataclass(frozen=True)
class Claimed:
    """The key is new (or its abandoned record was taken over): carry the request out."""


@dataclass(frozen=True)
class Replay:
    """The key already answered this request: send that answer again."""

    status: int
    headers: dict[str, str]
    body: bytes


@dataclass(frozen=True)
class Reused:
    """The key was used for a different request."""


@dataclass(frozen=True)
class InFlight:
    """The first request with the key is still running; `retry_after_s` until it should be done."""

    retry_after_s: int


Claim = Claimed | Replay | Reused | InFlight


def purge_expired(session: Session, now: datetime, limit: int = PURGE_BATCH) -> int:
    """Delete up to `limit` records whose `expires_at` passed; how many were deleted."""
    ids = session.scalars(select(IdempotencyRecord.id).where(IdempotencyRecord.expires_at < now)
                          .order_by(IdempotencyRecord.expires_at).limit(limit)).all()
    if ids:
        session.execute(delete(IdempotencyRecord).where(IdempotencyRecord.id.in_(ids)))
    return len(ids)


def _find(session: Session, key_id: int, key: str) -> IdempotencyRecord | None:
    return session.scalars(select(IdempotencyRecord).where(
        IdempotencyRecord.key_id == key_id, IdempotencyRecord.idempotency_key == key)).first()


def claim(store: Store, key_id: int, key: str, fingerprint: str, *, ttl: timedelta, lease: timedelta,
          now: datetime | None = None) -> Claim:
    """What to do with a request carrying `key` (of API key `key_id`) whose fingerprint is
    `fingerprint` (sha256 hex): `Claimed` (recorded as in flight for `lease`), `Replay`, `Reused`
    or `InFlight`. Two claims of one new key at once: one is `Claimed`, the other sees its record."""
    for _ in range(2):
        now = now or utcnow()
        try:
            with store.session() as session:
                purge_expired(session, now)
                record = _find(session, key_id, key)
                if record is not None and as_utc(record.expires_at) < now:
                    session.delete(record)
                    session.flush()
                    record = None
                if record is None:
                    session.add(IdempotencyRecord(key_id=key_id, idempotency_key=key, fingerprint=fingerprint,
                                                  state=IN_FLIGHT, created=now, locked_until=now + lease,
                                                  expires_at=now + ttl))
                    session.flush()
                    return Claimed()
                if record.fingerprint != fingerprint:
                    return Reused()
                if record.state == DONE:
                    return Replay(int(record.status or 0), dict(record.headers or {}), bytes(record.body or b""))
                locked_until = as_utc(record.locked_until)
                if locked_until > now:
                    remaining = int((locked_until - now).total_seconds() + 0.999)
                    return InFlight(max(1, min(remaining, IN_FLIGHT_RETRY_AFTER_S)))
                record.locked_until = now + lease  # abandoned by a process that died: take it over
                record.expires_at = now + ttl
                return Claimed()
        except IntegrityError:  # a concurrent claim inserted the key first: read its record
            now = None
            continue
    return InFlight(1)


def record_answer(session: Session, key_id: int, key: str, status: int, headers: dict[str, str],
                  body: bytes) -> None:
    """Store the answer of the claimed request in `session` (the write's own transaction, or `complete`'s)."""
    record = _find(session, key_id, key)
    if record is None:  # purged meanwhile (a lease longer than the ttl): nothing to replay
        return
    record.state, record.status, record.headers, record.body = DONE, status, headers, body


def forget_answer(session: Session, key_id: int, key: str) -> None:
    """Back to in flight (the write that stored its answer was undone): `release` then forgets it."""
    record = _find(session, key_id, key)
    if record is not None:
        record.state, record.status, record.headers, record.body = IN_FLIGHT, None, None, None


def complete(store: Store, key_id: int, key: str, status: int, headers: dict[str, str], body: bytes) -> None:
    """Store the answer of the claimed request (committed before the answer is sent)."""
    with store.session() as session:
        record_answer(session, key_id, key, status, headers, body)


def release(store: Store, key_id: int, key: str) -> None:
    """Forget an in-flight key: the request gave no answer to replay, a retry carries it out anew."""
    with store.session() as session:
        session.execute(delete(IdempotencyRecord).where(
            IdempotencyRecord.key_id == key_id, IdempotencyRecord.idempotency_key == key,
            IdempotencyRecord.state == IN_FLIGHT))
