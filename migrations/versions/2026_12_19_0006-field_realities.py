"""decisions: the arms available to each decision and whether it was delivered

Revision ID: 0006_field_realities
Revises: 0004_prior_snapshots
Create Date: 2026-12-19 09:00:00

Adds nullable columns to ``decisions`` (and to ``voided_decisions``, which keeps every column
of a voided decision):

- ``available_arms``: JSON list of the arm indices the decision was made among, in index order;
  NULL: every arm of its config version (every decision made before this revision);
- ``delivered`` (boolean) and ``delivered_at`` (timestamp): whether the intervention reached the
  player and when; NULL: not reported (every decision made before this revision).

Downgrading drops the columns and nothing else.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op


revision: str = '0006_field_realities'
down_revision: str | None = '0004_prior_snapshots'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


TABLES = ('decisions', 'voided_decisions')


def upgrade() -> None:
    for table in TABLES:
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.add_column(sa.Column('available_arms', sa.JSON(), nullable=True))
            batch_op.add_column(sa.Column('delivered', sa.Boolean(), nullable=True))
            batch_op.add_column(sa.Column('delivered_at', sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    for table in reversed(TABLES):
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.drop_column('delivered_at')
            batch_op.drop_column('delivered')
            batch_op.drop_column('available_arms')
