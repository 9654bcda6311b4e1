"""audit tables refuse TRUNCATE (PostgreSQL)

The row triggers of 0001 refuse UPDATE and DELETE on ``audit_events``, but PostgreSQL's ``TRUNCATE`` fires no row
trigger: it emptied the append-only log in one statement. A ``BEFORE TRUNCATE`` statement trigger now refuses it
on ``audit_events``, on ``audit_outbox`` (events not chained yet: the chainer deletes the rows it chains, never
truncates) and on ``audit_chain_head`` (the head the chain is checked against), also when a table is one of
several named by one TRUNCATE (the whole statement is refused).

SQLite has no TRUNCATE: its equivalent, ``DELETE FROM audit_events`` without WHERE, would use the "truncate
optimisation", which SQLite skips on a table with a DELETE trigger, so 0001's row trigger already refuses it
(tests/service/test_audit_guards.py proves both).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-22 05:00:00.000000
"""

from __future__ import annotations

from alembic import op

revision = '0004'
down_revision = '0003'
branch_labels = None
depends_on = None

GUARDED = ("audit_events", "audit_outbox", "audit_chain_head")


def upgrade() -> None:
    if op.get_bind().dialect.name != "postgresql":
        return
    op.execute("""
        CREATE FUNCTION rff_audit_no_truncate() RETURNS trigger LANGUAGE plpgsql AS $$
        BEGIN RAISE EXCEPTION '% is append-only (TRUNCATE refused)', TG_TABLE_NAME; END $$;
    """)
    for table in GUARDED:
        op.execute(f"CREATE TRIGGER {table}_no_truncate BEFORE TRUNCATE ON {table} "
                   "FOR EACH STATEMENT EXECUTE FUNCTION rff_audit_no_truncate()")


def downgrade() -> None:
    if op.get_bind().dialect.name != "postgresql":
        return
    for table in GUARDED:
        op.execute(f"DROP TRIGGER IF EXISTS {table}_no_truncate ON {table}")
    op.execute("DROP FUNCTION IF EXISTS rff_audit_no_truncate()")
