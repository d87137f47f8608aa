"""key lifecycle: expiry and last use of API keys

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-16 19:10:00

Both columns are nullable, so existing keys keep working: no expiry, never used yet.
batch_alter_table lets SQLite (which cannot drop a column in older versions) downgrade too.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0002'
down_revision = '0001'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('api_keys', schema=None) as batch_op:
        batch_op.add_column(sa.Column('expires_at', sa.DateTime(timezone=True), nullable=True))
        batch_op.add_column(sa.Column('last_used_at', sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('api_keys', schema=None) as batch_op:
        batch_op.drop_column('last_used_at')
        batch_op.drop_column('expires_at')
