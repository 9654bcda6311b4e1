"""audit outbox: request-path events are committed here and chained into audit_events in batches

A deletion request used to append its events to the chain inside its own transaction, holding the chain head's
row lock until its commit, so every request in every API process queued behind the one holding it. Now the
request commits its events to ``audit_outbox`` (no lock) and a chainer moves them into the chain in batches
(``service.audit_log.chain_pending``). Outbox rows are never updated (trigger); the chainer deletes the rows
it chained in the same transaction.

Downgrading refuses while events wait in the outbox (they would be lost): chain them first (any API process or
the sweeper does; ``rff-service chain-audit`` does it once).

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-16 16:45:00.000000
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0002'
down_revision = '0001'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('audit_outbox',
    sa.Column('position', sa.BigInteger().with_variant(sa.Integer(), 'sqlite'), autoincrement=True,
              nullable=False),
    sa.Column('id', sa.String(length=36), nullable=False),
    sa.Column('tenant_id', sa.String(length=36), nullable=False),
    sa.Column('created_at', sa.String(length=40), nullable=False),
    sa.Column('event_type', sa.String(length=60), nullable=False),
    sa.Column('actor', sa.String(length=100), nullable=False),
    sa.Column('model_id', sa.String(length=36), nullable=True),
    sa.Column('model_version_id', sa.String(length=36), nullable=True),
    sa.Column('request_id', sa.String(length=36), nullable=True),
    sa.Column('job_id', sa.String(length=36), nullable=True),
    sa.Column('trajectory_keys', sa.JSON(), nullable=False),
    sa.Column('payload', sa.JSON(), nullable=False),
    sa.PrimaryKeyConstraint('position'),
    sa.UniqueConstraint('id')
    )
    if op.get_bind().dialect.name == "postgresql":
        op.execute("""
            CREATE FUNCTION rff_audit_outbox_no_update() RETURNS trigger LANGUAGE plpgsql AS $$
            BEGIN RAISE EXCEPTION 'audit_outbox rows are never updated (UPDATE refused)'; END $$;
        """)
        op.execute("""
            CREATE TRIGGER audit_outbox_no_update BEFORE UPDATE ON audit_outbox
            FOR EACH ROW EXECUTE FUNCTION rff_audit_outbox_no_update();
        """)
    elif op.get_bind().dialect.name == "sqlite":
        op.execute("""
            CREATE TRIGGER audit_outbox_no_update BEFORE UPDATE ON audit_outbox
            BEGIN SELECT RAISE(ABORT, 'audit_outbox rows are never updated (UPDATE refused)'); END;
        """)


def downgrade() -> None:
    waiting = op.get_bind().execute(sa.text("SELECT count(*) FROM audit_outbox")).scalar_one()
    if waiting:
        raise RuntimeError(f"{waiting} audit events are waiting in audit_outbox; chain them first "
                           "('rff-service chain-audit') so that downgrading loses none")
    if op.get_bind().dialect.name == "postgresql":
        op.execute("DROP TRIGGER IF EXISTS audit_outbox_no_update ON audit_outbox")
        op.execute("DROP FUNCTION IF EXISTS rff_audit_outbox_no_update()")
    elif op.get_bind().dialect.name == "sqlite":
        op.execute("DROP TRIGGER IF EXISTS audit_outbox_no_update")
    op.drop_table('audit_outbox')
