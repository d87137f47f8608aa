"""row ids 64-bit on PostgreSQL

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16 19:40:00

The API takes ids up to 2**63 - 1, SQLite's INTEGER PRIMARY KEY range. PostgreSQL's INTEGER is
32-bit: an id past 2**31 - 1 in a request failed there ("integer out of range") instead of
finding nothing, and a table could not grow past it. On PostgreSQL every id and every foreign
key to one becomes BIGINT, and the id sequences too; on SQLite nothing changes.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0003'
down_revision = '0002'
branch_labels = None
depends_on = None

# table -> its id-typed columns (its own id first, then foreign keys to ids).
ID_COLUMNS = {
    'api_keys': ('id',),
    'models': ('id',),
    'trees': ('id',),
    'vocabularies': ('id',),
    'enrollment_jobs': ('id', 'key_id'),
    'identification_log': ('id', 'key_id'),
    'surfaces': ('id', 'tree_id'),
    'images': ('id', 'surface_id'),
    'enrollment_items': ('id', 'job_id', 'surface_id', 'image_id'),
    'signatures': ('id', 'image_id'),
}


def _retype(to: sa.types.TypeEngine, sequence_type: str) -> None:
    bind = op.get_bind()
    if bind.dialect.name != 'postgresql':
        return
    for table, columns in ID_COLUMNS.items():
        for column in columns:
            op.alter_column(table, column, type_=to)
        sequence = bind.execute(sa.text("SELECT pg_get_serial_sequence(:t, 'id')"), {'t': table}).scalar()
        if sequence is not None:
            op.execute(f'ALTER SEQUENCE {sequence} AS {sequence_type}')


def upgrade() -> None:
    _retype(sa.BigInteger(), 'bigint')


def downgrade() -> None:
    # Fails, changing nothing, when an id past 2**31 - 1 exists.
    _retype(sa.Integer(), 'integer')
