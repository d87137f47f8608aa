"""API key rows on SQLite and PostgreSQL (`-k postgres`): expiry and revoke make a key inactive,
its last use is written at most once per LAST_USED_RESOLUTION."""

from __future__ import annotations

from datetime import timedelta

import pytest
from sqlalchemy import select

from indexer.store.database import Store
from indexer.store.keys import (
    LAST_USED_RESOLUTION,
    as_utc,
    create_api_key,
    find_api_key,
    inactive_reason,
    revoke_api_key,
    touch_api_key,
)
from indexer.store.schema import ApiKey, utcnow


@pytest.fixture
def store(database_url, tmp_path):
    store = Store(database_url, tmp_path / "data")
    yield store
    store.dispose()


def last_used(store: Store, key_id: int):
    with store.sessionmaker() as session:
        return as_utc(session.scalar(select(ApiKey.last_used_at).where(ApiKey.id == key_id)))


def test_last_use_is_written_once_per_resolution(store):
    with store.session() as session:
        key, row = create_api_key(session, "lookup")
        key_id = row.id
    start = utcnow()
    steps = [(timedelta(0), True), (timedelta(seconds=30), False), (LAST_USED_RESOLUTION - timedelta(seconds=1), False),
             (LAST_USED_RESOLUTION + timedelta(seconds=1), True), (LAST_USED_RESOLUTION + timedelta(seconds=2), False)]
    written = start
    for offset, expect_write in steps:
        with store.sessionmaker() as session:
            assert touch_api_key(session, find_api_key(session, key), now=start + offset) is expect_write, offset
        written = start + offset if expect_write else written
        assert abs(last_used(store, key_id) - written) < timedelta(milliseconds=1)


def test_a_stale_row_does_not_write_twice(store):
    """Two processes that read the row before either wrote: the conditional UPDATE lets one write."""
    with store.session() as session:
        key, _ = create_api_key(session, "identify")
    now = utcnow()
    with store.sessionmaker() as first, store.sessionmaker() as second:
        row_a, row_b = find_api_key(first, key), find_api_key(second, key)
        assert touch_api_key(first, row_a, now=now) is True
        assert touch_api_key(second, row_b, now=now + timedelta(seconds=1)) is False


def test_expired_and_revoked_keys_are_inactive(store):
    with store.session() as session:
        soon, soon_row = create_api_key(session, "identify", expires_at=utcnow() + timedelta(hours=1))
        kept, kept_row = create_api_key(session, "enroll")
        soon_id, kept_id = soon_row.id, kept_row.id
    with store.sessionmaker() as session:
        row = find_api_key(session, soon)
        assert row is not None and inactive_reason(row) is None
        assert inactive_reason(row, now=utcnow() + timedelta(hours=2)).startswith("expired")
    with store.session() as session:
        assert revoke_api_key(session, kept_id)[1] is True
    with store.session() as session:
        row, revoked_now = revoke_api_key(session, kept_id)
        assert revoked_now is False and inactive_reason(row).startswith("revoked")
        assert find_api_key(session, kept) is None and find_api_key(session, soon).id == soon_id
        with pytest.raises(LookupError):
            revoke_api_key(session, 999)


def test_an_expiry_must_be_aware_and_in_the_future(store):
    with store.session() as session:
        with pytest.raises(ValueError, match="not in the future"):
            create_api_key(session, "identify", expires_at=utcnow() - timedelta(seconds=1))
        with pytest.raises(ValueError, match="timezone-aware"):
            create_api_key(session, "identify", expires_at=utcnow().replace(tzinfo=None) + timedelta(days=1))
        with pytest.raises(ValueError, match="unknown role"):
            create_api_key(session, "root")
