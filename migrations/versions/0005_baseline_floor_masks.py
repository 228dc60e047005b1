"""Reward baseline and exploration floor of a policy; the action mask of a decision

Existing policies get the article's behaviour: no baseline (b = 0, kind "none"), no floor.
Existing decisions had every action allowed (mask NULL).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-16 04:15:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("baseline_kind", sa.String(length=40), nullable=False, server_default="none")
        )
        batch_op.add_column(sa.Column("baseline_rate", sa.Float(), nullable=False, server_default="0.1"))
        batch_op.add_column(sa.Column("baseline_value", sa.Float(), nullable=False, server_default="0"))
        batch_op.add_column(sa.Column("min_probability", sa.Float(), nullable=False, server_default="0"))
    with op.batch_alter_table("decisions", schema=None) as batch_op:
        batch_op.add_column(sa.Column("allowed", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("decisions", schema=None) as batch_op:
        batch_op.drop_column("allowed")
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.drop_column("min_probability")
        batch_op.drop_column("baseline_value")
        batch_op.drop_column("baseline_rate")
        batch_op.drop_column("baseline_kind")
