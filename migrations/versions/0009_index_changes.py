"""the index change log: generation -> photos added or removed

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-25 04:00:00

index_changes holds, for each bump of `index_generation`, the photos that commit added or removed
(or one `all` row for a change that cannot be listed), so a process whose index is behind applies
the difference instead of rebuilding from every BoW row. Empty at first: an index behind the
generation of this migration is rebuilt once, as before.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0009'
down_revision = '0008'
branch_labels = None
depends_on = None

ROW_ID = sa.Integer().with_variant(sa.BigInteger(), 'postgresql')


def upgrade() -> None:
    op.create_table(
        'index_changes',
        sa.Column('id', ROW_ID, primary_key=True),
        sa.Column('generation', ROW_ID, nullable=False),
        sa.Column('image_id', ROW_ID, nullable=True),
        sa.Column('change', sa.String(length=8), nullable=False),
        sqlite_autoincrement=True,
    )
    op.create_index('ix_index_changes_generation', 'index_changes', ['generation'])


def downgrade() -> None:
    op.drop_index('ix_index_changes_generation', table_name='index_changes')
    op.drop_table('index_changes')
