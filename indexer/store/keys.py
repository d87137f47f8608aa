"""API keys: only the sha256 of a key is stored; a key is shown once, when it is created.

A key is active until it is revoked (`revoke_api_key`) or its `expires_at` passes; every lookup
reads the row, so a revoke or an expiry holds from the next request on (no cache). The time a key
was last accepted is written at most once per `LAST_USED_RESOLUTION` per key (`touch_api_key`),
not on every request.
"""

from __future__ import annotations

import hashlib
import logging
import secrets
from datetime import UTC, datetime, timedelta

from sqlalchemy import or_, select, update
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from indexer.store.schema import ROLES, ApiKey, utcnow

LAST_USED_RESOLUTION = timedelta(minutes=1)
log = logging.getLogger(__name__)


def hash_api_key(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


def as_utc(moment: datetime | None) -> datetime | None:
    """A stored time as an aware UTC datetime (SQLite gives the stored UTC time back naive)."""
    if moment is None:
        return None
    return moment.replace(tzinfo=UTC) if moment.tzinfo is None else moment.astimezone(UTC)


def create_api_key(session: Session, role: str, label: str | None = None,
                   expires_at: datetime | None = None) -> tuple[str, ApiKey]:
    """A new random key for `role`, valid until `expires_at` (aware datetime; None = no expiry);
    only its hash is stored. Returns (the key, its row)."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; expected one of {ROLES}")
    if expires_at is not None:
        if expires_at.tzinfo is None:
            raise ValueError("expires_at must be timezone-aware")
        if expires_at <= utcnow():
            raise ValueError(f"expiry {expires_at.isoformat()} is not in the future")
    key = "bk_" + secrets.token_urlsafe(32)
    row = ApiKey(key_hash=hash_api_key(key), role=role, label=label, expires_at=as_utc(expires_at))
    session.add(row)
    session.flush()
    return key, row


def lookup_api_key(session: Session, key: str) -> ApiKey | None:
    """The row of `key` whether active or not, or None when no such key was ever made."""
    return session.scalars(select(ApiKey).where(ApiKey.key_hash == hash_api_key(key))).first()


def inactive_reason(row: ApiKey, now: datetime | None = None) -> str | None:
    """Why the key of `row` is refused ("revoked ..." / "expired ..."), or None while active."""
    now = now or utcnow()
    if row.revoked is not None:
        return f"revoked {as_utc(row.revoked):%Y-%m-%d %H:%M:%S} UTC"
    expires = as_utc(row.expires_at)
    if expires is not None and expires <= now:
        return f"expired {expires:%Y-%m-%d %H:%M:%S} UTC"
    return None


def find_api_key(session: Session, key: str) -> ApiKey | None:
    """The active (neither revoked nor expired) row of `key`, or None."""
    row = lookup_api_key(session, key)
    if row is None or inactive_reason(row) is not None:
        return None
    return row


def revoke_api_key(session: Session, key_id: int) -> tuple[ApiKey, bool]:
    """Revoke the key with row id `key_id` (from `barkid keys list`). Returns (its row, whether it
    was revoked now: False when it already was, its first revoke time is kept). LookupError when
    there is no such key."""
    row = session.get(ApiKey, key_id)
    if row is None:
        raise LookupError(f"no API key with id {key_id}")
    if row.revoked is not None:
        return row, False
    row.revoked = utcnow()
    session.flush()
    return row, True


def touch_api_key(session: Session, row: ApiKey, now: datetime | None = None) -> bool:
    """Record that the key of `row` was just accepted, unless that was recorded less than
    `LAST_USED_RESOLUTION` ago (then nothing is written). Commits `session`. The conditional
    UPDATE keeps it to one write per key and minute across processes too. Best effort: a database
    that cannot take the write now (locked, read-only) is logged and the request goes on.
    Returns whether a write was made."""
    now = now or utcnow()
    last = as_utc(row.last_used_at)
    if last is not None and now - last < LAST_USED_RESOLUTION:
        return False
    try:
        done = session.execute(
            update(ApiKey)
            .where(ApiKey.id == row.id,
                   or_(ApiKey.last_used_at.is_(None), ApiKey.last_used_at < now - LAST_USED_RESOLUTION))
            .values(last_used_at=now)
            .execution_options(synchronize_session=False)
        )
        session.commit()
    except SQLAlchemyError as error:
        session.rollback()
        log.warning("could not record the last use of API key %s: %s", row.id, error)
        return False
    return bool(done.rowcount)
