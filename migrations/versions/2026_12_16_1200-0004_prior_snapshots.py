"""prior snapshots: the population priors decisions are pooled with

Revision ID: 0004_prior_snapshots
Revises: 0003_decision_distribution
Create Date: 2026-12-16 12:00:00

Adds the table ``prior_snapshots``: one immutable row per computed prior (experiment, config
version, period key, cut-off, the prior's JSON text, how many players and observations it used,
when it was made), with UNIQUE (experiment_id, config_version, period) so that one snapshot per
period exists however many processes compute it, and an index for the latest snapshot of an
experiment's version. ``decisions`` and ``voided_decisions`` get the nullable column
``prior_snapshot_id``: the snapshot a decision was pooled with (NULL: decided without one; every
decision made before this revision). Downgrading drops the column and the table and nothing else.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op


revision: str = '0004_prior_snapshots'
down_revision: str | None = '0003_decision_distribution'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


TABLES = ('decisions', 'voided_decisions')


def upgrade() -> None:
    op.create_table('prior_snapshots',
    sa.Column('id', sa.BigInteger().with_variant(sa.Integer(), 'sqlite'), autoincrement=True, nullable=False),
    sa.Column('experiment_id', sa.BigInteger().with_variant(sa.Integer(), 'sqlite'), nullable=False),
    sa.Column('config_version', sa.Integer(), nullable=False),
    sa.Column('period', sa.String(length=64), nullable=False),
    sa.Column('cutoff', sa.DateTime(timezone=True), nullable=False),
    sa.Column('params', sa.Text(), nullable=True),
    sa.Column('players', sa.Integer(), nullable=False),
    sa.Column('observations', sa.BigInteger(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['experiment_id'], ['experiments.id'], name=op.f('fk_prior_snapshots_experiment_id_experiments'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_prior_snapshots')),
    sa.UniqueConstraint('experiment_id', 'config_version', 'period', name=op.f('uq_prior_snapshots_experiment_id_config_version_period'))
    )
    with op.batch_alter_table('prior_snapshots', schema=None) as batch_op:
        batch_op.create_index('ix_prior_snapshots_latest', ['experiment_id', 'config_version', 'id'], unique=False)
    for table in TABLES:
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.add_column(sa.Column('prior_snapshot_id', sa.BigInteger(), nullable=True))


def downgrade() -> None:
    for table in reversed(TABLES):
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.drop_column('prior_snapshot_id')
    with op.batch_alter_table('prior_snapshots', schema=None) as batch_op:
        batch_op.drop_index('ix_prior_snapshots_latest')
    op.drop_table('prior_snapshots')
