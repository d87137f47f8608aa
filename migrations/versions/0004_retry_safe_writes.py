"""retry-safe writes and sync: idempotency keys, one label per tree's surface, tree versions

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-16 19:50:00

- ``idempotency_keys``: the stored answers of POSTs sent with an ``Idempotency-Key``.
- ``surfaces``: (tree_id, label) unique. Two requests at once could give one tree two surfaces
  of the same label before; such duplicates are renamed ``<label>~<id>`` (the oldest keeps the
  label), so no photo is lost. A unique index, not a constraint: SQLite adds it in place (a
  rebuilt table would cascade its drop to the photos).
- ``trees``: ``version`` (1) and ``updated_at`` (= ``created``) for the ETag and sync filters;
  added in place on SQLite too (a constant default, then the real values).
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0004'
down_revision = '0003'
branch_labels = None
depends_on = None

RowIdType = sa.Integer().with_variant(sa.BigInteger(), 'postgresql')
LABEL_LENGTH = 200


def _rename_duplicate_labels() -> None:
    bind = op.get_bind()
    rows = bind.execute(sa.text(
        'SELECT s.id, s.label FROM surfaces s WHERE EXISTS (SELECT 1 FROM surfaces o WHERE '
        'o.tree_id = s.tree_id AND o.label = s.label AND o.id < s.id) ORDER BY s.id')).all()
    for surface_id, label in rows:
        suffix = f'~{surface_id}'
        bind.execute(sa.text('UPDATE surfaces SET label = :label WHERE id = :id'),
                     {'label': label[:LABEL_LENGTH - len(suffix)] + suffix, 'id': surface_id})


def upgrade() -> None:
    op.create_table(
        'idempotency_keys',
        sa.Column('id', RowIdType, primary_key=True),
        sa.Column('key_id', RowIdType, sa.ForeignKey('api_keys.id', ondelete='CASCADE'), nullable=False),
        sa.Column('idempotency_key', sa.String(255), nullable=False),
        sa.Column('fingerprint', sa.String(64), nullable=False),
        sa.Column('state', sa.String(16), nullable=False),
        sa.Column('status', sa.Integer(), nullable=True),
        sa.Column('headers', sa.JSON(), nullable=True),
        sa.Column('body', sa.LargeBinary(), nullable=True),
        sa.Column('created', sa.DateTime(timezone=True), nullable=False),
        sa.Column('locked_until', sa.DateTime(timezone=True), nullable=False),
        sa.Column('expires_at', sa.DateTime(timezone=True), nullable=False),
        sa.UniqueConstraint('key_id', 'idempotency_key', name='uq_idempotency_keys_key'),
    )
    op.create_index('ix_idempotency_keys_expires_at', 'idempotency_keys', ['expires_at'])

    _rename_duplicate_labels()
    op.create_index('uq_surfaces_tree_label', 'surfaces', ['tree_id', 'label'], unique=True)

    op.add_column('trees', sa.Column('version', sa.Integer(), nullable=False, server_default='1'))
    op.add_column('trees', sa.Column('updated_at', sa.DateTime(timezone=True), nullable=False,
                                     server_default='1970-01-01 00:00:00'))
    op.execute('UPDATE trees SET updated_at = created')
    if op.get_bind().dialect.name == 'postgresql':
        op.alter_column('trees', 'version', server_default=None)
        op.alter_column('trees', 'updated_at', server_default=None)
    op.create_index('ix_trees_updated_at', 'trees', ['updated_at'])


def _drop_tree_column(name: str) -> None:
    # SQLite drops a column in place (3.35+); alembic's batch mode would rebuild the table, and
    # dropping the old one would cascade to the surfaces.
    if op.get_bind().dialect.name == 'sqlite':
        op.execute(f'ALTER TABLE trees DROP COLUMN {name}')
    else:
        op.drop_column('trees', name)


def downgrade() -> None:
    op.drop_index('ix_trees_updated_at', table_name='trees')
    _drop_tree_column('updated_at')
    _drop_tree_column('version')
    op.drop_index('uq_surfaces_tree_label', table_name='surfaces')
    op.drop_index('ix_idempotency_keys_expires_at', table_name='idempotency_keys')
    op.drop_table('idempotency_keys')
