"""Reward windows: a policy's wait and default reward; a decision's activation and reward source

Decisions made before this revision were active from their creation (activated_at = created_at),
and their rewards came from clients.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16 04:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.add_column(sa.Column("reward_wait_seconds", sa.Float(), nullable=True))
        batch_op.add_column(sa.Column("default_reward", sa.Float(), nullable=True))
    with op.batch_alter_table("decisions", schema=None) as batch_op:
        batch_op.add_column(sa.Column("activated_at", sa.DateTime(timezone=True), nullable=True))
        batch_op.add_column(sa.Column("reward_source", sa.String(length=16), nullable=True))
    op.execute("UPDATE decisions SET activated_at = created_at")
    op.execute("UPDATE decisions SET reward_source = 'client' WHERE reward IS NOT NULL")
    op.create_index(
        "ix_decisions_open",
        "decisions",
        ["policy_id", "activated_at"],
        postgresql_where=sa.text("reward IS NULL"),
        sqlite_where=sa.text("reward IS NULL"),
    )


def downgrade() -> None:
    op.drop_index("ix_decisions_open", table_name="decisions")
    with op.batch_alter_table("decisions", schema=None) as batch_op:
        batch_op.drop_column("reward_source")
        batch_op.drop_column("activated_at")
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.drop_column("default_reward")
        batch_op.drop_column("reward_wait_seconds")
