"""decisions: the distribution over the arms and the reason of each decision

Revision ID: 0002_decision_distribution
Revises: 0001_initial
Create Date: 2026-12-16 09:00:00

Adds two nullable columns to ``decisions``:

- ``probabilities``: JSON list of K floats, the probability the policy gave each arm (stored as
  JSON text, so every float comes back bit for bit);
- ``reason``: which branch of the policy chose the arm (``app.bandit.REASONS``).

Decisions made before this revision keep NULL in both: their distribution was not logged.
Downgrading drops the two columns and nothing else.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op


revision: str = '0002_decision_distribution'
down_revision: str | None = '0001_initial'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('decisions', schema=None) as batch_op:
        batch_op.add_column(sa.Column('probabilities', sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column('reason', sa.String(length=16), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('decisions', schema=None) as batch_op:
        batch_op.drop_column('reason')
        batch_op.drop_column('probabilities')
