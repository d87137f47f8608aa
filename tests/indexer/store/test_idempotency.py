"""Stored Idempotency-Key answers on SQLite and PostgreSQL (`-k postgres`): claim, replay, reuse,
in flight, abandoned, release and lazy expiry; and the migration that made a surface's label unique
per tree, on a database that holds duplicates."""

from __future__ import annotations

from datetime import timedelta

import pytest
from alembic import command
from sqlalchemy import func, select, text
from sqlalchemy.exc import IntegrityError

from indexer.store.database import Store, alembic_config, make_engine
from indexer.store.idempotency import (
    Claimed,
    InFlight,
    Replay,
    Reused,
    claim,
    complete,
    forget_answer,
    record_answer,
    release,
)
from indexer.store.keys import create_api_key
from indexer.store.schema import IdempotencyRecord, Surface, Tree, utcnow
from tests.indexer.store.conftest import add_tree_surface

TTL = timedelta(hours=24)
LEASE = timedelta(minutes=10)


@pytest.fixture
def store(database_url, tmp_path):
    store = Store(database_url, tmp_path / "data")
    yield store
    store.dispose()


@pytest.fixture
def key_ids(store):
    with store.session() as session:
        rows = [create_api_key(session, "enroll")[1] for _ in range(2)]
        session.flush()
        return [row.id for row in rows]


def records(store: Store) -> int:
    with store.sessionmaker() as session:
        return int(session.scalar(select(func.count()).select_from(IdempotencyRecord)))


def test_a_claimed_key_is_in_flight_then_replayed_and_refused_for_another_request(store, key_ids):
    key_id = key_ids[0]
    assert claim(store, key_id, "k1", "a" * 64, ttl=TTL, lease=LEASE) == Claimed()
    in_flight = claim(store, key_id, "k1", "a" * 64, ttl=TTL, lease=LEASE)
    assert isinstance(in_flight, InFlight) and 1 <= in_flight.retry_after_s <= LEASE.total_seconds()
    complete(store, key_id, "k1", 201, {"content-type": "application/json"}, b'{"id": 5}')
    assert claim(store, key_id, "k1", "a" * 64, ttl=TTL, lease=LEASE) == Replay(
        201, {"content-type": "application/json"}, b'{"id": 5}')
    assert claim(store, key_id, "k1", "b" * 64, ttl=TTL, lease=LEASE) == Reused()
    assert claim(store, key_ids[1], "k1", "b" * 64, ttl=TTL, lease=LEASE) == Claimed()  # another API key


def test_an_answer_recorded_in_the_writes_transaction_commits_and_rolls_back_with_the_write(store, key_ids):
    key_id = key_ids[0]
    assert claim(store, key_id, "w", "a" * 64, ttl=TTL, lease=LEASE) == Claimed()
    with pytest.raises(RuntimeError), store.session() as session:  # the write fails before its commit
        add_tree_surface(session, "rolled-back", "f1")
        record_answer(session, key_id, "w", 201, {"content-type": "application/json"}, b'{"id": 1}')
        raise RuntimeError("cut off")
    assert isinstance(claim(store, key_id, "w", "a" * 64, ttl=TTL, lease=LEASE), InFlight)  # no answer
    with store.session() as session:
        add_tree_surface(session, "committed", "f1")
        record_answer(session, key_id, "w", 201, {"content-type": "application/json"}, b'{"id": 2}')
    assert claim(store, key_id, "w", "a" * 64, ttl=TTL, lease=LEASE) == Replay(
        201, {"content-type": "application/json"}, b'{"id": 2}')
    with store.sessionmaker() as session:
        assert session.scalars(select(Tree.external_ref)).all() == ["committed"]
    with store.session() as session:  # the write undone by a compensating transaction
        forget_answer(session, key_id, "w")
    assert isinstance(claim(store, key_id, "w", "a" * 64, ttl=TTL, lease=LEASE), InFlight)
    release(store, key_id, "w")
    assert claim(store, key_id, "w", "a" * 64, ttl=TTL, lease=LEASE) == Claimed()


def test_a_released_or_abandoned_key_is_carried_out_again(store, key_ids):
    key_id = key_ids[0]
    assert claim(store, key_id, "gone", "a" * 64, ttl=TTL, lease=LEASE) == Claimed()
    release(store, key_id, "gone")
    assert claim(store, key_id, "gone", "a" * 64, ttl=TTL, lease=LEASE) == Claimed()
    start = utcnow() - LEASE - timedelta(seconds=1)
    assert claim(store, key_id, "died", "a" * 64, ttl=TTL, lease=LEASE, now=start) == Claimed()
    assert claim(store, key_id, "died", "a" * 64, ttl=TTL, lease=LEASE) == Claimed()
    assert isinstance(claim(store, key_id, "died", "a" * 64, ttl=TTL, lease=LEASE), InFlight)


def test_expired_records_are_purged_by_later_claims(store, key_ids):
    key_id = key_ids[0]
    long_ago = utcnow() - TTL - timedelta(minutes=1)
    for n in range(3):
        assert claim(store, key_id, f"old-{n}", "a" * 64, ttl=TTL, lease=LEASE, now=long_ago) == Claimed()
        complete(store, key_id, f"old-{n}", 201, {}, b"{}")
    assert records(store) == 3
    assert claim(store, key_id, "old-0", "b" * 64, ttl=TTL, lease=LEASE) == Claimed()  # expired: a new key
    assert records(store) == 1


def test_the_same_label_twice_on_one_tree_is_refused_by_the_schema(store):
    with pytest.raises(IntegrityError):
        with store.session() as session:
            tree, _ = add_tree_surface(session, "T-1", "T-1_frame-1")
            session.add(Surface(tree_id=tree.id, label="T-1_frame-1"))
            session.flush()


def test_the_migration_renames_duplicate_labels_and_keeps_every_surface(database_url):
    config = alembic_config(database_url)
    command.upgrade(config, "0003")
    engine = make_engine(database_url)
    try:
        with engine.begin() as connection:
            connection.execute(text("INSERT INTO trees (id, external_ref, metadata, created) "
                                    "VALUES (1, 'T-1', '{}', '2026-01-01 00:00:00')"))
            for surface_id in (1, 2, 3):
                connection.execute(text("INSERT INTO surfaces (id, tree_id, label, created) VALUES "
                                        "(:id, 1, 'T-1_frame-1', '2026-01-01 00:00:00')"), {"id": surface_id})
        command.upgrade(config, "0004")
        with engine.connect() as connection:
            labels = connection.execute(text("SELECT id, label FROM surfaces ORDER BY id")).all()
            tree = connection.execute(text("SELECT version, updated_at, created FROM trees")).one()
    finally:
        engine.dispose()
    assert [tuple(r) for r in labels] == [(1, "T-1_frame-1"), (2, "T-1_frame-1~2"), (3, "T-1_frame-1~3")]
    assert tree[0] == 1 and str(tree[1])[:10] == str(tree[2])[:10] == "2026-01-01"
