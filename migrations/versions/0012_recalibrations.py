"""threshold recalibrations from the gallery as leased jobs: recalibrations

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-25 06:10:00

One row per recalibration of the novel-surface threshold from the gallery's own impostor scores
(`indexer.serving.recalibration`): queued → running → done | failed, worked by the one process
holding its lease (`lease_owner`, `lease_until`, as enrollment_jobs since 0008). `active` is 1
while the row is queued or running and NULL after: its unique index lets one recalibration at a
time be active per database, on SQLite and PostgreSQL alike (NULLs never collide).
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0012'
down_revision = '0011'
branch_labels = None
depends_on = None

ROW_ID = sa.Integer().with_variant(sa.BigInteger(), 'postgresql')


def upgrade() -> None:
    op.create_table(
        'recalibrations',
        sa.Column('id', ROW_ID, primary_key=True),
        sa.Column('status', sa.String(length=16), nullable=False),
        sa.Column('active', sa.Integer(), nullable=True),
        sa.Column('trigger', sa.String(length=200), nullable=False),
        sa.Column('sample', sa.Integer(), nullable=False),
        sa.Column('done', sa.Integer(), nullable=False),
        sa.Column('result', sa.JSON(), nullable=True),
        sa.Column('error', sa.Text(), nullable=True),
        sa.Column('lease_owner', sa.String(length=200), nullable=True),
        sa.Column('lease_until', sa.DateTime(timezone=True), nullable=True),
        sa.Column('created', sa.DateTime(timezone=True), nullable=False),
        sa.Column('started', sa.DateTime(timezone=True), nullable=True),
        sa.Column('finished', sa.DateTime(timezone=True), nullable=True),
        sa.UniqueConstraint('active', name='uq_recalibrations_active'),
        sqlite_autoincrement=True,
    )


def downgrade() -> None:
    op.drop_table('recalibrations')
