"""decisions: the arms available to each decision

Revision ID: 0006_field_realities
Revises: 0004_prior_snapshots
Create Date: 2026-12-19 09:00:00

Adds one nullable column to ``decisions`` (and to ``voided_decisions``, which keeps every column
of a voided decision):

- ``available_arms``: JSON list of the arm indices the decision was made among, in index order;
  NULL: every arm of its config version (every decision made before this revision).

Downgrading drops the column and nothing else.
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


def downgrade() -> None:
    for table in reversed(TABLES):
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.drop_column('available_arms')
