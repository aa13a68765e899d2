"""roles and audit: key roles manager and analyst, key expiry, the audit log

Revision ID: 0005_roles_audit
Revises: 0004_prior_snapshots
Create Date: 2026-12-19 12:00:00

``api_keys``: the role check allows admin, manager, analyst and client (existing admin and client
keys keep their role and scope: admin global, client of one experiment); manager keys belong to
one experiment, analyst keys to one experiment or to all (NULL); the nullable column
``expires_at`` (NULL: never expires; every key made before this revision). Adds the append-only
table ``audit_log`` (one row per write to a study made with a key) with an index for paging an
experiment's rows. Downgrading drops the table and the column and restores the two-role checks;
it refuses while manager or analyst keys exist (they would not fit the old checks): revoke and
delete them first.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op


revision: str = '0005_roles_audit'
down_revision: str | None = '0004_prior_snapshots'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

BigId = sa.BigInteger().with_variant(sa.Integer(), 'sqlite')

ROLE_NEW = "role IN ('admin', 'manager', 'analyst', 'client')"
SCOPE_NEW = ("(role = 'admin' AND experiment_id IS NULL) OR role = 'analyst' "
             "OR (role IN ('manager', 'client') AND experiment_id IS NOT NULL)")
ROLE_OLD = "role IN ('admin', 'client')"
SCOPE_OLD = "(role = 'admin' AND experiment_id IS NULL) OR (role = 'client' AND experiment_id IS NOT NULL)"


def _checks(role: str, scope: str) -> None:
    with op.batch_alter_table('api_keys', schema=None, recreate='always') as batch_op:
        batch_op.drop_constraint(op.f('ck_api_keys_role'), type_='check')
        batch_op.drop_constraint(op.f('ck_api_keys_scope'), type_='check')
        batch_op.create_check_constraint(op.f('ck_api_keys_role'), role)
        batch_op.create_check_constraint(op.f('ck_api_keys_scope'), scope)


def upgrade() -> None:
    with op.batch_alter_table('api_keys', schema=None) as batch_op:
        batch_op.add_column(sa.Column('expires_at', sa.DateTime(timezone=True), nullable=True))
    _checks(ROLE_NEW, SCOPE_NEW)
    op.create_table('audit_log',
    sa.Column('id', BigId, autoincrement=True, nullable=False),
    sa.Column('at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('experiment_id', BigId, nullable=True),
    sa.Column('key_id', sa.String(length=40), nullable=False),
    sa.Column('role', sa.String(length=16), nullable=False),
    sa.Column('action', sa.String(length=32), nullable=False),
    sa.Column('object_id', sa.String(length=64), nullable=True),
    sa.Column('version_before', sa.Integer(), nullable=True),
    sa.Column('version_after', sa.Integer(), nullable=True),
    sa.Column('changed', sa.Boolean(), nullable=False),
    sa.Column('detail', sa.JSON(none_as_null=True), nullable=True),
    sa.ForeignKeyConstraint(['experiment_id'], ['experiments.id'], name=op.f('fk_audit_log_experiment_id_experiments'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_audit_log'))
    )
    with op.batch_alter_table('audit_log', schema=None) as batch_op:
        batch_op.create_index('ix_audit_log_experiment', ['experiment_id', 'id'], unique=False)


def downgrade() -> None:
    left = op.get_bind().execute(sa.text(
        "SELECT count(*) FROM api_keys WHERE role NOT IN ('admin', 'client')")).scalar()
    if left:  # checked before anything changes (SQLite's DDL is not rolled back)
        raise RuntimeError(f"{left} manager or analyst keys exist; delete them before downgrading")
    with op.batch_alter_table('audit_log', schema=None) as batch_op:
        batch_op.drop_index('ix_audit_log_experiment')
    op.drop_table('audit_log')
    _checks(ROLE_OLD, SCOPE_OLD)
    with op.batch_alter_table('api_keys', schema=None) as batch_op:
        batch_op.drop_column('expires_at')
