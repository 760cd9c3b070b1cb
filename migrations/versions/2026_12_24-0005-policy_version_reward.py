"""policy_versions.reward_weights_sha256 / reward_config_sha256: a version's learned reward

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-24 01:00:00
"""

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("policy_versions", schema=None) as batch_op:
        batch_op.add_column(sa.Column("reward_weights_sha256", sa.String(length=64), nullable=True))
        batch_op.add_column(sa.Column("reward_config_sha256", sa.String(length=64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("policy_versions", schema=None) as batch_op:
        batch_op.drop_column("reward_config_sha256")
        batch_op.drop_column("reward_weights_sha256")
