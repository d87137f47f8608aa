"""identification candidates: a tree's sightings by index instead of from the log's JSON

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-25 04:10:00

identification_candidates holds (identification_id, tree_id, key_id, score) for each tree a
logged identification saw at or above its threshold, indexed on (tree_id, identification_id) and
(tree_id, key_id, identification_id). It is filled from the existing log here (each row's result
JSON read once, in batches) and by every identification from now on.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0010'
down_revision = '0009'
branch_labels = None
depends_on = None

ROW_ID = sa.Integer().with_variant(sa.BigInteger(), 'postgresql')
BATCH = 2000


def _sightings(result: dict | None) -> dict[int, float]:
    """tree id -> score of the candidates at or above the result's threshold."""
    result = result or {}
    threshold = result.get('threshold', 0) or 0
    found: dict[int, float] = {}
    for candidate in result.get('candidates') or []:
        tree_id, score = candidate.get('tree_id'), candidate.get('score', 0)
        if isinstance(tree_id, int) and isinstance(score, (int, float)) and score >= threshold:
            found.setdefault(tree_id, float(score))
    return found


def upgrade() -> None:
    candidates = op.create_table(
        'identification_candidates',
        sa.Column('identification_id', ROW_ID, sa.ForeignKey('identification_log.id', ondelete='CASCADE'),
                  primary_key=True),
        sa.Column('tree_id', ROW_ID, primary_key=True),
        sa.Column('key_id', ROW_ID, sa.ForeignKey('api_keys.id', ondelete='SET NULL'), nullable=True),
        sa.Column('score', sa.Float(), nullable=False),
    )
    op.create_index('ix_identification_candidates_tree', 'identification_candidates',
                    ['tree_id', 'identification_id'])
    op.create_index('ix_identification_candidates_tree_key', 'identification_candidates',
                    ['tree_id', 'key_id', 'identification_id'])
    log = sa.table('identification_log', sa.column('id', ROW_ID), sa.column('key_id', ROW_ID),
                   sa.column('result', sa.JSON()))
    bind = op.get_bind()
    after = 0
    while True:
        rows = bind.execute(sa.select(log.c.id, log.c.key_id, log.c.result).where(log.c.id > after)
                            .order_by(log.c.id).limit(BATCH)).all()
        if not rows:
            return
        values = [{'identification_id': row_id, 'tree_id': tree_id, 'key_id': key_id, 'score': score}
                  for row_id, key_id, result in rows for tree_id, score in _sightings(result).items()]
        if values:
            bind.execute(candidates.insert(), values)
        after = rows[-1][0]


def downgrade() -> None:
    op.drop_index('ix_identification_candidates_tree_key', table_name='identification_candidates')
    op.drop_index('ix_identification_candidates_tree', table_name='identification_candidates')
    op.drop_table('identification_candidates')
