"""bulk jobs a client manages: retries, end-of-job callbacks, items by status

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-16 20:00:00

enrollment_jobs gains `retry_of` (the job a retry job enrolls again), `callback_url` and
`callback` (the delivery record of the end-of-job POST); all nullable, so existing jobs read as
"no retry, no callback". enrollment_items gains an index on (job_id, status, id) for the paged
item listing filtered by status.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None

ROW_ID = sa.Integer().with_variant(sa.BigInteger(), 'postgresql')


def upgrade() -> None:
    with op.batch_alter_table('enrollment_jobs', schema=None) as batch_op:
        batch_op.add_column(sa.Column('retry_of', ROW_ID, nullable=True))
        batch_op.add_column(sa.Column('callback_url', sa.String(length=2000), nullable=True))
        batch_op.add_column(sa.Column('callback', sa.JSON(), nullable=True))
    op.create_index('ix_enrollment_items_job_status', 'enrollment_items', ['job_id', 'status', 'id'])


def downgrade() -> None:
    op.drop_index('ix_enrollment_items_job_status', table_name='enrollment_items')
    with op.batch_alter_table('enrollment_jobs', schema=None) as batch_op:
        batch_op.drop_column('callback')
        batch_op.drop_column('callback_url')
        batch_op.drop_column('retry_of')
