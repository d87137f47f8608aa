"""Row ids clients see are never given twice, on a real SQLite file and a real PostgreSQL database
(`-k postgres`): a deleted newest row's id does not come back, and migration 0007 turns an existing
SQLite file's tables AUTOINCREMENT while keeping every row and the cascades between them."""

from __future__ import annotations

import sqlite3

from alembic import command
from sqlalchemy import delete

from indexer.store.database import Store, alembic_config, upgrade_database
from indexer.store.schema import ApiKey, EnrollmentJob, IdentificationLog, ImageRecord, Surface, Tree


def _new_rows(session, tag: str) -> dict[str, object]:
    tree = Tree(external_ref=f"ID-tree-{tag}")
    session.add(tree)
    session.flush()
    surface = Surface(tree_id=tree.id, label=f"ID-tree-{tag}_frame-1")
    session.add(surface)
    session.flush()
    rows = {"tree": tree, "surface": surface,
            "image": ImageRecord(surface_id=surface.id, sha256=tag * 64, width=1, height=1, bytes=1),
            "key": ApiKey(key_hash=tag * 64, role="identify"),
            "job": EnrollmentJob(),
            "identification": IdentificationLog(result={}, novel=True, latency_ms=1.0)}
    session.add_all(list(rows.values()))
    session.flush()
    return {name: row.id for name, row in rows.items()}


def test_the_id_of_a_deleted_newest_row_is_never_given_again(database_url, tmp_path):
    store = Store(database_url, tmp_path)
    try:
        with store.session() as session:
            first = _new_rows(session, "a")
        with store.session() as session:
            for model in (IdentificationLog, EnrollmentJob, ApiKey, Tree):
                session.execute(delete(model))  # the tree's surface and image go by cascade
        with store.session() as session:
            second = _new_rows(session, "b")
    finally:
        store.dispose()
    for name, old_id in first.items():
        assert second[name] > old_id, name


def test_migration_0007_keeps_rows_and_cascades_and_stops_id_reuse(tmp_path):
    path = tmp_path / "barkid.sqlite"
    url = f"sqlite:///{path}"
    upgrade_database(url, "0006")
    with sqlite3.connect(path) as connection:
        for ref in ("a", "b", "c"):
            connection.execute("INSERT INTO trees (external_ref, metadata, created, version, updated_at) "
                               "VALUES (?, '{}', '2026-01-01', 1, '2026-01-01')", (ref,))
        connection.execute("INSERT INTO surfaces (tree_id, label, created) VALUES (3, 's', '2026-01-01')")
    upgrade_database(url)
    with sqlite3.connect(path) as connection:
        connection.execute("PRAGMA foreign_keys=ON")
        assert connection.execute("SELECT id, external_ref FROM trees ORDER BY id").fetchall() == [
            (1, "a"), (2, "b"), (3, "c")]
        assert connection.execute("SELECT tree_id, label FROM surfaces").fetchall() == [(3, "s")]
        assert connection.execute("PRAGMA foreign_key_check").fetchall() == []
        connection.execute("DELETE FROM trees WHERE id = 3")
        assert connection.execute("SELECT count(*) FROM surfaces").fetchone() == (0,)  # cascaded
        connection.execute("INSERT INTO trees (external_ref, metadata, created, version, updated_at) "
                           "VALUES ('d', '{}', '2026-01-01', 1, '2026-01-01')")
        assert connection.execute("SELECT id FROM trees WHERE external_ref = 'd'").fetchone() == (4,)
    command.downgrade(alembic_config(url), "0006")
    with sqlite3.connect(path) as connection:
        assert "AUTOINCREMENT" not in connection.execute(
            "SELECT sql FROM sqlite_master WHERE name = 'trees'").fetchone()[0]
        assert [r[0] for r in connection.execute("SELECT external_ref FROM trees ORDER BY id")] == ["a", "b", "d"]
