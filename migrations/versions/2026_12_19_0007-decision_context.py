"""decisions: the day's context

Revision ID: 0007_decision_context
Revises: 0006_field_realities
Create Date: 2026-12-19 23:30:00

Adds the nullable text column ``context`` to ``decisions`` (and to ``voided_decisions``, which
keeps every column of a voided decision): the JSON object of the context features' values the
decision was made in (docs/context.md); NULL: none sent (every decision made before this
revision).

Downgrading drops the column and nothing else.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op


revision: str = '0007_decision_context'
down_revision: str | None = '0006_field_realities'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


TABLES = ('decisions', 'voided_decisions')


def upgrade() -> None:
    for table in TABLES:
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.add_column(sa.Column('context', sa.Text(), nullable=True))


def downgrade() -> None:
    for table in reversed(TABLES):
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.drop_column('context')
