"""decisions: available arms, delivery and offline plans

Revision ID: 0006_field_realities
Revises: 0004_prior_snapshots
Create Date: 2026-12-19 09:00:00

Adds nullable columns to ``decisions`` (and to ``voided_decisions``, which keeps every column
of a voided decision):

- ``available_arms``: JSON list of the arm indices the decision was made among, in index order;
  NULL: every arm of its config version (every decision made before this revision);
- ``delivered`` (boolean) and ``delivered_at`` (timestamp): whether the intervention reached the
  player and when; NULL: not reported (every decision made before this revision);
- ``plan_id``: the offline plan the decision was recorded from; NULL: decided live;

and the table ``plans`` (immutable offline plans, one row each, going with their player).

Downgrading drops the table and the columns and nothing else.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op


revision: str = '0006_field_realities'
down_revision: str | None = '0005_roles_audit'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


TABLES = ('decisions', 'voided_decisions')


def upgrade() -> None:
    op.create_table(
        'plans',
        sa.Column('id', sa.String(length=40), nullable=False),
        sa.Column('player_id', sa.BigInteger().with_variant(sa.Integer(), 'sqlite'), nullable=False),
        sa.Column('config_version', sa.Integer(), nullable=False),
        sa.Column('start_date', sa.Date(), nullable=False),
        sa.Column('days', sa.Integer(), nullable=False),
        sa.Column('first_day', sa.Integer(), nullable=False),
        sa.Column('basis', sa.JSON(), nullable=False),
        sa.Column('entries', sa.JSON(), nullable=False),
        sa.Column('available_arms', sa.JSON(), nullable=True),
        sa.Column('prior_snapshot_id', sa.BigInteger(), nullable=True),
        sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(['player_id'], ['players.id'], name=op.f('fk_plans_player_id_players'),
                                ondelete='CASCADE'),
        sa.PrimaryKeyConstraint('id', name=op.f('pk_plans')),
    )
    op.create_index(op.f('ix_plans_player_id'), 'plans', ['player_id'], unique=False)
    for table in TABLES:
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.add_column(sa.Column('available_arms', sa.JSON(), nullable=True))
            batch_op.add_column(sa.Column('delivered', sa.Boolean(), nullable=True))
            batch_op.add_column(sa.Column('delivered_at', sa.DateTime(timezone=True), nullable=True))
            batch_op.add_column(sa.Column('plan_id', sa.String(length=40), nullable=True))


def downgrade() -> None:
    for table in reversed(TABLES):
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.drop_column('plan_id')
            batch_op.drop_column('delivered_at')
            batch_op.drop_column('delivered')
            batch_op.drop_column('available_arms')
    op.drop_index(op.f('ix_plans_player_id'), table_name='plans')
    op.drop_table('plans')
