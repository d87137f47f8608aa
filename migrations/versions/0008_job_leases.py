"""job leases: one process works a bulk job at a time

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-25 03:50:00

enrollment_jobs gains `lease_owner` (the process working the job, or sending its callback once it
ended) and `lease_until` (when another process may take it over). Both nullable: existing jobs
read as "held by nobody", so the first worker to look takes a job left queued or running.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0008'
down_revision = '0007'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('enrollment_jobs', schema=None) as batch_op:
        batch_op.add_column(sa.Column('lease_owner', sa.String(length=200), nullable=True))
        batch_op.add_column(sa.Column('lease_until', sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('enrollment_jobs', schema=None) as batch_op:
        batch_op.drop_column('lease_until')
        batch_op.drop_column('lease_owner')
