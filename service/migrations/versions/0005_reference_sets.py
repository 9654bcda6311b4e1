"""model_versions.reference_bundle: the membership audit's reference set, stored with the version it audits

The calibrated membership audit (rff_core.audit.membership) needs K reference agents trained on random halves
of the version's data. They do not depend on any deletion request, so a train job builds them once and every
request on that version reuses them. They are models trained on the data: a purge that removes data from the
version clears this bundle with the version's own weights.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-22 05:30:00.000000
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('model_versions') as batch:
        batch.add_column(sa.Column('reference_bundle', sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('model_versions') as batch:
        batch.drop_column('reference_bundle')
