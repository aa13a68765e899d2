"""date window of experiments, voided decisions

Experiments get ``calendar`` ('real' | 'virtual', default 'real') and the per-experiment overrides
``max_days_ahead`` / ``max_days_behind`` (NULL: the deployment's setting). ``voided_decisions``
keeps decisions an admin took out of a player's log: every column of ``decisions`` plus
``voided_at``, ``voided_by`` and ``void_reason``.

Revision ID: 0002_date_window_voids
Revises: 0001_initial
Create Date: 2026-12-16 09:10:00.000000
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op


revision: str = '0002_date_window_voids'
down_revision: str | None = '0001_initial'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('experiments', schema=None) as batch_op:
        batch_op.add_column(sa.Column('calendar', sa.String(length=16), server_default='real', nullable=False))
        batch_op.add_column(sa.Column('max_days_ahead', sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column('max_days_behind', sa.Integer(), nullable=True))
        batch_op.create_check_constraint(
            batch_op.f('ck_experiments_calendar'), "calendar IN ('real', 'virtual')"
        )

    op.create_table('voided_decisions',
    sa.Column('id', sa.String(length=40), nullable=False),
    sa.Column('player_id', sa.BigInteger().with_variant(sa.Integer(), 'sqlite'), nullable=False),
    sa.Column('day', sa.Integer(), nullable=False),
    sa.Column('date', sa.Date(), nullable=False),
    sa.Column('arm_index', sa.Integer(), nullable=False),
    sa.Column('propensity', sa.Double(), nullable=False),
    sa.Column('forced', sa.Boolean(), nullable=False),
    sa.Column('config_version', sa.Integer(), nullable=False),
    sa.Column('steps', sa.BigInteger(), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('rewarded_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('voided_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('voided_by', sa.String(length=64), nullable=False),
    sa.Column('void_reason', sa.Text(), nullable=True),
    sa.ForeignKeyConstraint(['player_id'], ['players.id'], name=op.f('fk_voided_decisions_player_id_players'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_voided_decisions'))
    )
    with op.batch_alter_table('voided_decisions', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_voided_decisions_player_id'), ['player_id'], unique=False)


def downgrade() -> None:
    with op.batch_alter_table('voided_decisions', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_voided_decisions_player_id'))

    op.drop_table('voided_decisions')
    with op.batch_alter_table('experiments', schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f('ck_experiments_calendar'), type_='check')
        batch_op.drop_column('max_days_behind')
        batch_op.drop_column('max_days_ahead')
        batch_op.drop_column('calendar')
