"""BoW vectors apart from the descriptors: signature_bows

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-25 04:25:00

signatures.bow moves to a table of its own, signature_bows(signature_id, bow), one row per
signature that has a BoW: an index rebuild then reads these small rows alone. In the signature's
row the BoW lay after the descriptor blob, so SQLite followed every descriptor's overflow pages
to reach it (8.3 GB read for a rebuild at 100,000 photos). The column is dropped in place (SQLite's
ALTER TABLE DROP COLUMN, PostgreSQL's likewise), never by rebuilding the table, whose DROP would
cascade into its children. Both rewrite the table once.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0011'
down_revision = '0010'
branch_labels = None
depends_on = None

ROW_ID = sa.Integer().with_variant(sa.BigInteger(), 'postgresql')


def upgrade() -> None:
    op.create_table(
        'signature_bows',
        sa.Column('signature_id', ROW_ID, sa.ForeignKey('signatures.id', ondelete='CASCADE'), primary_key=True),
        sa.Column('bow', sa.LargeBinary(), nullable=False),
    )
    op.execute('INSERT INTO signature_bows (signature_id, bow) SELECT id, bow FROM signatures WHERE bow IS NOT NULL')
    op.execute('ALTER TABLE signatures DROP COLUMN bow')


def downgrade() -> None:
    op.execute('ALTER TABLE signatures ADD COLUMN bow ' + ('BYTEA' if op.get_bind().dialect.name == 'postgresql'
                                                           else 'BLOB'))
    op.execute('UPDATE signatures SET bow = (SELECT b.bow FROM signature_bows b WHERE b.signature_id = signatures.id)')
    op.drop_table('signature_bows')
