"""ids never reused: AUTOINCREMENT on SQLite for the tables whose ids clients see

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-25 03:40:00

SQLite's plain INTEGER PRIMARY KEY gives a new row the highest id + 1, so once the newest tree,
photo or job is deleted its id names the next one. The tables whose ids clients see (trees,
surfaces, images, API keys, enrollment jobs and items, identifications) are rebuilt with
AUTOINCREMENT, whose counter (`sqlite_sequence`) starts at the highest id present and never goes
back. An id above that, deleted before this migration, cannot be known and may be given once more.
PostgreSQL's id sequences never go back already: nothing changes there.

The rebuild runs with foreign keys off (the DROP of a parent table would otherwise cascade into
its children), in one transaction of its own, checked by `PRAGMA foreign_key_check` before commit.
"""

from __future__ import annotations

from alembic import op

revision = '0007'
down_revision = '0006'
branch_labels = None
depends_on = None

TABLES = ('trees', 'surfaces', 'images', 'api_keys', 'enrollment_jobs', 'enrollment_items',
          'identification_log')


def _rebuild(autoincrement: bool) -> None:
    bind = op.get_bind()
    if bind.dialect.name != 'sqlite':
        return
    raw = bind.connection.dbapi_connection
    if raw.in_transaction:
        raw.commit()  # PRAGMA foreign_keys is a no-op inside a transaction
    raw.execute('PRAGMA foreign_keys=OFF')
    try:
        raw.execute('BEGIN IMMEDIATE')
        for table in TABLES:
            with op.batch_alter_table(table, recreate='always',
                                      table_kwargs={'sqlite_autoincrement': autoincrement}):
                pass
        broken = raw.execute('PRAGMA foreign_key_check').fetchall()
        if broken:
            raw.rollback()
            raise RuntimeError(f'foreign keys broken by the rebuild: {broken[:5]}')
        raw.commit()
    finally:
        raw.execute('PRAGMA foreign_keys=ON')


def upgrade() -> None:
    _rebuild(True)


def downgrade() -> None:
    _rebuild(False)
