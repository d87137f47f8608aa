"""A tree's sightings from `identification_candidates`, on a real SQLite file and a real PostgreSQL
database (`-k postgres`): written with each log row (only trees at or above the threshold), paged
newest first, filtered by key; and migration 0010 fills the table from an existing log."""

from __future__ import annotations

from alembic import command
from sqlalchemy import select

from indexer.serving.kept_identifications import log_candidates, sightings_of
from indexer.store.database import Store, alembic_config, upgrade_database
from indexer.store.keys import create_api_key
from indexer.store.schema import IdentificationCandidate, IdentificationLog


def _result(*scores: tuple[int, float], threshold: float = 10.0) -> dict:
    candidates = [{"tree_id": t, "score": s, "image_id": 100 + t} for t, s in scores]
    return {"threshold": threshold, "novel": False, "ambiguous": False, "candidates": candidates}


def _log(store: Store, result: dict, key_id: int | None) -> int:
    with store.session() as session:
        row = IdentificationLog(key_id=key_id, result=result, novel=False, latency_ms=1.0)
        session.add(row)
        session.flush()
        log_candidates(session, row)
        return row.id


def test_sightings_are_read_by_tree_newest_first_in_pages_and_by_key(database_url, tmp_path):
    store = Store(database_url, tmp_path)
    try:
        with store.session() as session:
            rows = [create_api_key(session, "identify")[1] for _ in range(2)]
            session.flush()
            keys = [row.id for row in rows]
        ids = [_log(store, _result((1, 30.0), (2, 12.0 + i)), keys[i % 2]) for i in range(7)]
        below = _log(store, _result((2, 40.0), (1, 5.0)), keys[0])  # tree 1 under the threshold
        with store.sessionmaker() as session:
            first, more = sightings_of(session, 1, None, None, 3)
            second, _ = sightings_of(session, 1, None, more, 3)
            everything, end = sightings_of(session, 1, None, None, 50)
            own, _ = sightings_of(session, 1, keys[1], None, 50)
            stored = session.scalars(select(IdentificationCandidate.tree_id)
                                     .where(IdentificationCandidate.identification_id == below)).all()
    finally:
        store.dispose()
    assert [s.identification_id for s in first] == ids[::-1][:3] and more == ids[-3]
    assert [s.identification_id for s in second] == ids[::-1][3:6]
    assert [s.identification_id for s in everything] == ids[::-1] and end is None
    assert [s.identification_id for s in own] == ids[1::2][::-1]
    assert all(s.answer and s.score == 30.0 and s.image_id == 101 for s in everything)
    assert stored == [2]


def test_migration_0010_fills_the_table_from_the_existing_log(database_url, tmp_path):
    upgrade_database(database_url, "0009")
    store = Store(database_url, tmp_path, upgrade=False)
    try:
        with store.session() as session:
            rows = [IdentificationLog(result=_result((3, 20.0), (4, 2.0)), novel=False, latency_ms=1.0),
                    IdentificationLog(result={"novel": True, "candidates": []}, novel=True, latency_ms=1.0)]
            session.add_all(rows)
            session.flush()
            logged = rows[0].id
        command.upgrade(alembic_config(database_url), "0010")
        with store.sessionmaker() as session:
            assert [(c.identification_id, c.tree_id, c.score) for c in
                    session.scalars(select(IdentificationCandidate))] == [(logged, 3, 20.0)]
            found, _ = sightings_of(session, 3, None, None, 10)
        assert [s.identification_id for s in found] == [logged]
    finally:
        store.dispose()
