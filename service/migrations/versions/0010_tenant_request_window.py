"""A per-tenant regulation window: tenants.request_window_days (null: the deployment's RFF_REQUEST_WINDOW_DAYS,
else one calendar month) and deletion_requests.window_days, the window a request got at intake (null: one calendar
month), from which its due_at and its extension limit are computed (see service.erasure.deadlines).

Existing requests get their window back from their rows: one whose due_at was never extended and is not one
calendar month after received_at was received under a window of days, (due_at − received_at) in whole days; every
other one keeps null (one calendar month, as migration 0009 assumed for the requests it back-filled).

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-22 10:00:00.000000
"""

from __future__ import annotations

import calendar
from datetime import UTC, datetime

import sqlalchemy as sa
from alembic import op

revision = '0010'
down_revision = '0009'
branch_labels = None
depends_on = None


def _add_month(t: datetime) -> datetime:
    """service.erasure.deadlines.add_months(t, 1), frozen here as migrations must not change with the code."""
    year, month = (t.year + 1, 1) if t.month == 12 else (t.year, t.month + 1)
    return t.replace(year=year, month=month, day=min(t.day, calendar.monthrange(year, month)[1]))


def _aware(value: datetime | str) -> datetime:
    if isinstance(value, str):  # SQLite without the model's type decorator
        value = datetime.fromisoformat(value)
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value


def upgrade() -> None:
    op.add_column('tenants', sa.Column('request_window_days', sa.SmallInteger(), nullable=True))
    op.add_column('deletion_requests', sa.Column('window_days', sa.SmallInteger(), nullable=True))
    bind = op.get_bind()
    table = sa.table('deletion_requests', sa.column('id', sa.String), sa.column('received_at', sa.DateTime(True)),
                     sa.column('due_at', sa.DateTime(True)), sa.column('extension_reason', sa.Text),
                     sa.column('window_days', sa.SmallInteger))
    rows = bind.execute(sa.select(table.c.id, table.c.received_at, table.c.due_at).where(
        table.c.due_at.is_not(None), table.c.extension_reason.is_(None))).all()
    for request_id, received, due in rows:
        received, due = _aware(received), _aware(due)
        if due != _add_month(received):
            bind.execute(table.update().where(table.c.id == request_id)
                         .values(window_days=round((due - received).total_seconds() / 86400)))


def downgrade() -> None:
    # ALTER TABLE … DROP COLUMN on SQLite too (3.35+), not batch mode's copy-and-drop of the table: dropping
    # ``tenants`` to rebuild it fails the foreign keys of every row that points at it.
    op.drop_column('deletion_requests', 'window_days')
    op.drop_column('tenants', 'request_window_days')
