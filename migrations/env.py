"""Alembic environment of barkid: the models' metadata, batch mode for SQLite, the store's engine
(so the SQLite pragmas apply during migrations too). The URL comes from the config's
``sqlalchemy.url`` set by `indexer.store.database.alembic_config`.

On PostgreSQL the migration transaction first takes a transaction-scoped advisory lock, so
service processes starting together against one database migrate one after the other (the
later ones then find the schema at head); SQLite's write lock does the same there."""

from __future__ import annotations

from alembic import context
from sqlalchemy import text

from indexer.store.database import make_engine
from indexer.store.schema import Base

config = context.config
target_metadata = Base.metadata
MIGRATION_LOCK = 0x6261726B6964  # "barkid": the advisory lock key of migrations


def _migrate(connection) -> None:
    context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=True)
    with context.begin_transaction():
        if connection.dialect.name == "postgresql":
            connection.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": MIGRATION_LOCK})
        context.run_migrations()


def run_migrations_offline() -> None:
    context.configure(url=config.get_main_option("sqlalchemy.url"), target_metadata=target_metadata,
                      literal_binds=True, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _migrate(connection)
        return
    engine = make_engine(config.get_main_option("sqlalchemy.url"))
    try:
        with engine.connect() as connection:
            _migrate(connection)
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
