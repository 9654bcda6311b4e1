"""blob deletions: the blobs a committed purge doomed, until they are gone from the artifact store

A result transaction purges old dataset and model versions and returns the blobs nothing references any more;
they used to be deleted after the commit from memory only, so a worker killed in between left them (personal
data) on disk with no trace. The transaction now records them here; the worker deletes them and the rows after
the commit, and the sweeper finishes the rows a dead worker left.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-22 05:00:00.000000
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0003'
down_revision = '0002'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('blob_deletions',
    sa.Column('id', sa.BigInteger().with_variant(sa.Integer(), 'sqlite'), autoincrement=True, nullable=False),
    sa.Column('digest', sa.String(length=64), nullable=False),
    sa.Column('job_id', sa.String(length=36), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('id')
    )
    op.create_index(op.f('ix_blob_deletions_digest'), 'blob_deletions', ['digest'], unique=False)
    op.create_index(op.f('ix_blob_deletions_job_id'), 'blob_deletions', ['job_id'], unique=False)


def downgrade() -> None:
    op.drop_index(op.f('ix_blob_deletions_job_id'), table_name='blob_deletions')
    op.drop_index(op.f('ix_blob_deletions_digest'), table_name='blob_deletions')
    op.drop_table('blob_deletions')
