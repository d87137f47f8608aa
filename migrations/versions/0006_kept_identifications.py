"""kept identifications: the query photo of an identification, for drawing its matches

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16 20:20:00

identification_log gains `photo_path` (the query photo under the data dir, kept
`identification_retention_days`; null when not kept or removed since) and `photo_expires_at`
(when it is removed), with an index on `photo_expires_at` for the removal of expired photos.
Existing rows read as "photo not kept".
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0006'
down_revision = '0005'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('identification_log', schema=None) as batch_op:
        batch_op.add_column(sa.Column('photo_path', sa.String(length=500), nullable=True))
        batch_op.add_column(sa.Column('photo_expires_at', sa.DateTime(timezone=True), nullable=True))
        batch_op.create_index('ix_identification_log_photo_expires_at', ['photo_expires_at'])


def downgrade() -> None:
    with op.batch_alter_table('identification_log', schema=None) as batch_op:
        batch_op.drop_index('ix_identification_log_photo_expires_at')
        batch_op.drop_column('photo_expires_at')
        batch_op.drop_column('photo_path')
