"""A service's database as the tests read it, whichever the database engine (a SQLite file `Path` or a
database URL `str`): row counts, one query; and copying a database into another (how the
service tests' PostgreSQL template gets the SQLite template's vocabulary and keys)."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any

from sqlalchemy import func, inspect, select, text

from indexer.store.database import make_engine, upgrade_database
from indexer.store.schema import Base

Database = Path | str  # a SQLite file, or a SQLAlchemy URL
DATABASE_ENGINES = ("sqlite", "postgres")  # the parameter ids: `-k postgres` selects the PostgreSQL half


def database_snapshot(database: Database) -> dict[str, int]:
    """Row counts of every table, read-only (what "nothing written" is checked against)."""
    if isinstance(database, Path):
        with sqlite3.connect(f"file:{database}?mode=ro", uri=True) as connection:
            tables = [r[0] for r in connection.execute("SELECT name FROM sqlite_master WHERE type='table'")]
            return {t: connection.execute(f'SELECT count(*) FROM "{t}"').fetchone()[0] for t in tables}
    engine = make_engine(database)
    try:
        with engine.connect() as connection:
            tables = inspect(connection).get_table_names()
            return {t: connection.execute(text(f'SELECT count(*) FROM "{t}"')).scalar_one() for t in tables}
    finally:
        engine.dispose()


def query_rows(database: Database, sql: str, **params: Any) -> list[tuple]:
    """The rows of one read-only SQL query (``:name`` parameters)."""
    url = f"sqlite:///file:{database}?mode=ro&uri=true" if isinstance(database, Path) else database
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            return [tuple(r) for r in connection.execute(text(sql), params)]
    finally:
        engine.dispose()


def copy_database(source_url: str, target_url: str) -> None:
    """Migrate `target_url` to head and copy every row of `source_url` into it, parents first.
    On PostgreSQL the id sequences are then moved past the copied ids (rows inserted with
    explicit ids do not advance them)."""
    upgrade_database(target_url)
    source, target = make_engine(source_url), make_engine(target_url)
    try:
        with source.connect() as reading, target.begin() as writing:
            for table in Base.metadata.sorted_tables:
                rows = [dict(r._mapping) for r in reading.execute(select(table))]
                if rows:
                    writing.execute(table.insert(), rows)
                if writing.dialect.name == "postgresql" and "id" in table.c:
                    top = writing.execute(select(func.max(table.c.id))).scalar_one()
                    writing.execute(text("SELECT setval(pg_get_serial_sequence(:t, 'id'), :n, :called)"),
                                    {"t": table.name, "n": top or 1, "called": top is not None})
    finally:
        source.dispose()
        target.dispose()
