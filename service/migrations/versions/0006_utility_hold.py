"""model_versions.status and jobs.attention: a run the utility gate flagged is held for a person's decision

A run whose return after unlearning fell below the configured share of the return before (issue 15's utility
gate) registers its model version as ``held``: no alias moves to it and no job starts from it. Its jobs end in
``needs_attention`` with ``jobs.attention`` saying why and what an operator can decide (accept or retry). The
column is general: later failure kinds that need a person reuse it. Existing versions are ``ready``.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-22 08:00:00.000000
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0006'
down_revision = '0005'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('model_versions') as batch:
        batch.add_column(sa.Column('status', sa.String(length=16), nullable=False, server_default='ready'))
    with op.batch_alter_table('jobs') as batch:
        batch.add_column(sa.Column('attention', sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('jobs') as batch:
        batch.drop_column('attention')
    with op.batch_alter_table('model_versions') as batch:
        batch.drop_column('status')
