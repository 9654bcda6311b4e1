"""audit_tree_nodes: the RFC 9162 Merkle tree over the audit log (every perfect subtree's hash)

Written with the events in their transaction (service.ledger.tree) and append-only as audit_events is: triggers
refuse UPDATE and DELETE (PostgreSQL and SQLite) and TRUNCATE (PostgreSQL, with 0004's function). A database with
events from before this revision gets their leaves computed by the first append or proof after it (the tree's
leaves are RFC 8785 JSON, which a migration should not have to compute).

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-22 08:00:00.000000
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0007'
down_revision = '0006'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('audit_tree_nodes',
                    sa.Column('level', sa.SmallInteger(), autoincrement=False, nullable=False),
                    sa.Column('idx', sa.BigInteger(), autoincrement=False, nullable=False),
                    sa.Column('hash', sa.String(length=64), nullable=False),
                    sa.PrimaryKeyConstraint('level', 'idx'))
    dialect = op.get_bind().dialect.name
    if dialect == "postgresql":
        op.execute("""
            CREATE FUNCTION rff_audit_tree_append_only() RETURNS trigger LANGUAGE plpgsql AS $$
            BEGIN RAISE EXCEPTION 'audit_tree_nodes is append-only (% refused)', TG_OP; END $$;
        """)
        op.execute("CREATE TRIGGER audit_tree_nodes_append_only BEFORE UPDATE OR DELETE ON audit_tree_nodes "
                   "FOR EACH ROW EXECUTE FUNCTION rff_audit_tree_append_only()")
        op.execute("CREATE TRIGGER audit_tree_nodes_no_truncate BEFORE TRUNCATE ON audit_tree_nodes "
                   "FOR EACH STATEMENT EXECUTE FUNCTION rff_audit_no_truncate()")
    elif dialect == "sqlite":
        for verb in ("UPDATE", "DELETE"):
            op.execute(f"""
                CREATE TRIGGER audit_tree_nodes_no_{verb.lower()} BEFORE {verb} ON audit_tree_nodes
                BEGIN SELECT RAISE(ABORT, 'audit_tree_nodes is append-only ({verb} refused)'); END;
            """)


def downgrade() -> None:
    dialect = op.get_bind().dialect.name
    if dialect == "postgresql":
        op.execute("DROP TRIGGER IF EXISTS audit_tree_nodes_no_truncate ON audit_tree_nodes")
        op.execute("DROP TRIGGER IF EXISTS audit_tree_nodes_append_only ON audit_tree_nodes")
        op.execute("DROP FUNCTION IF EXISTS rff_audit_tree_append_only()")
    op.drop_table('audit_tree_nodes')
