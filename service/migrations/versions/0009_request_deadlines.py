"""Request lifecycle with a deadline: deletion_requests.external_id, received_at, due_at and extension_reason
(see service.erasure.deadlines). Existing requests get received_at = created_at and due_at one calendar month
later, computed here in Python so SQLite and PostgreSQL agree on the month arithmetic.

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-22 09:35:00.000000
"""

from __future__ import annotations

import calendar
from datetime import UTC, datetime

import sqlalchemy as sa
from alembic import op

revision = '0009'
down_revision = '0008'
branch_labels = None
depends_on = None


def _add_month(t: datetime) -> datetime:
    """service.erasure.deadlines.add_months(t, 1), frozen here as migrations must not change with the code."""
    year, month = (t.year + 1, 1) if t.month == 12 else (t.year, t.month + 1)
    return t.replace(year=year, month=month, day=min(t.day, calendar.monthrange(year, month)[1]))


def upgrade() -> None:
    with op.batch_alter_table('deletion_requests') as batch:
        batch.add_column(sa.Column('external_id', sa.String(255), nullable=True))
        batch.add_column(sa.Column('received_at', sa.DateTime(timezone=True), nullable=True))
        batch.add_column(sa.Column('due_at', sa.DateTime(timezone=True), nullable=True))
        batch.add_column(sa.Column('extension_reason', sa.Text(), nullable=True))
    bind = op.get_bind()
    table = sa.table('deletion_requests', sa.column('id', sa.String), sa.column('created_at', sa.DateTime(True)),
                     sa.column('received_at', sa.DateTime(True)), sa.column('due_at', sa.DateTime(True)))
    for request_id, created in bind.execute(sa.select(table.c.id, table.c.created_at)).all():
        if isinstance(created, str):  # SQLite without the model's type decorator
            created = datetime.fromisoformat(created)
        if created.tzinfo is None:
            created = created.replace(tzinfo=UTC)
        bind.execute(table.update().where(table.c.id == request_id)
                     .values(received_at=created, due_at=_add_month(created)))
    with op.batch_alter_table('deletion_requests') as batch:
        batch.alter_column('received_at', existing_type=sa.DateTime(timezone=True), nullable=False)
    op.create_index('ix_deletion_requests_tenant_external', 'deletion_requests', ['tenant_id', 'external_id'])
    op.create_index('ix_deletion_requests_tenant_due', 'deletion_requests', ['tenant_id', 'due_at'])


def downgrade() -> None:
    op.drop_index('ix_deletion_requests_tenant_due', 'deletion_requests')
    op.drop_index('ix_deletion_requests_tenant_external', 'deletion_requests')
    with op.batch_alter_table('deletion_requests') as batch:
        batch.drop_column('extension_reason')
        batch.drop_column('due_at')
        batch.drop_column('received_at')
        batch.drop_column('external_id')
