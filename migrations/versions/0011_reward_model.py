"""The reward model of a policy: its options and its weights W

Existing policies keep their behaviour: no reward model (kind "none"), W NULL.

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-16 06:20:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0011"
down_revision: str | None = "0010"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("reward_model_kind", sa.String(length=40), nullable=False, server_default="none")
        )
        batch_op.add_column(sa.Column("reward_model_rate", sa.Float(), nullable=False, server_default="0.3"))
        batch_op.add_column(
            sa.Column("reward_model_step", sa.String(length=40), nullable=False, server_default="natural")
        )
        batch_op.add_column(sa.Column("reward_model_weights", sa.LargeBinary(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.drop_column("reward_model_weights")
        batch_op.drop_column("reward_model_step")
        batch_op.drop_column("reward_model_rate")
        batch_op.drop_column("reward_model_kind")
