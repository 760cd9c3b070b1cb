"""alias history; description and tags on policy versions

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-16 05:00:00
"""

from alembic import op
import sqlalchemy as sa


revision = '0002'
down_revision = '0001'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('alias_changes',
    sa.Column('id', sa.Integer(), autoincrement=True, nullable=False),
    sa.Column('policy_name', sa.String(length=200), nullable=False),
    sa.Column('alias', sa.String(length=64), nullable=False),
    sa.Column('version', sa.Integer(), nullable=True),
    sa.Column('previous_version', sa.Integer(), nullable=True),
    sa.Column('changed_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('key_name', sa.String(length=200), nullable=True),
    sa.ForeignKeyConstraint(['policy_name'], ['policies.name'], name=op.f('fk_alias_changes_policy_name_policies'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_alias_changes'))
    )
    with op.batch_alter_table('alias_changes', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_alias_changes_policy_name'), ['policy_name'], unique=False)
    with op.batch_alter_table('policy_versions', schema=None) as batch_op:
        batch_op.add_column(sa.Column('description', sa.Text(), nullable=True))
        batch_op.add_column(sa.Column('tags', sa.JSON(), nullable=False, server_default='{}'))


def downgrade() -> None:
    with op.batch_alter_table('policy_versions', schema=None) as batch_op:
        batch_op.drop_column('tags')
        batch_op.drop_column('description')
    with op.batch_alter_table('alias_changes', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_alias_changes_policy_name'))
    op.drop_table('alias_changes')
