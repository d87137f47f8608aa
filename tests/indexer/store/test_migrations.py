"""The Alembic revisions, every one that exists, on SQLite and on PostgreSQL (`-k postgres`): each
upgrades from the one before and downgrades back, the schema at head matches the models, and
two processes migrating one empty database at once both succeed."""

from __future__ import annotations

import subprocess
import sys

from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import inspect, text

from indexer.store.database import alembic_config, make_engine, upgrade_database
from indexer.store.schema import Base
from tests.app.conftest import REPO


def revisions_base_to_head(url: str) -> list[str]:
    """Every revision id, oldest first (one line of history: the project keeps a single head)."""
    script = ScriptDirectory.from_config(alembic_config(url))
    heads = script.get_heads()
    assert len(heads) == 1, f"migrations have several heads {heads}: merge them"
    return [r.revision for r in reversed(list(script.walk_revisions("base", heads[0])))]


def current(url: str) -> set[str]:
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            return set(MigrationContext.configure(connection).get_current_heads())
    finally:
        engine.dispose()


def schema_differences(url: str) -> list:
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            return compare_metadata(MigrationContext.configure(connection), Base.metadata)
    finally:
        engine.dispose()


def tables(url: str) -> set[str]:
    engine = make_engine(url)
    try:
        return set(inspect(engine).get_table_names())
    finally:
        engine.dispose()


def test_every_revision_upgrades_then_downgrades_one_step_at_a_time(database_url):
    revisions = revisions_base_to_head(database_url)
    config = alembic_config(database_url)
    for revision in revisions:
        command.upgrade(config, revision)
        assert current(database_url) == {revision}
    assert schema_differences(database_url) == []
    for below in reversed([None, *revisions[:-1]]):
        command.downgrade(config, "-1")
        assert current(database_url) == ({below} if below else set())
    assert tables(database_url) <= {"alembic_version"}
    upgrade_database(database_url)
    assert current(database_url) == {revisions[-1]}
    assert schema_differences(database_url) == []


def test_two_processes_migrating_one_empty_database_at_once_both_succeed(database_url):
    code = "import sys; from indexer.store.database import upgrade_database; upgrade_database(sys.argv[1])"
    processes = [subprocess.Popen([sys.executable, "-c", code, database_url], cwd=REPO,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for _ in range(2)]
    outputs = [p.communicate(timeout=120)[0] for p in processes]
    assert [p.returncode for p in processes] == [0, 0], outputs
    assert current(database_url) == {revisions_base_to_head(database_url)[-1]}
    engine = make_engine(database_url)
    try:
        with engine.connect() as connection:
            assert connection.execute(text("SELECT count(*) FROM alembic_version")).scalar_one() == 1
    finally:
        engine.dispose()
