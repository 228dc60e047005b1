"""The reward log (each reward applied: its update, value and source), kept when decisions are pruned

The log outlives the decisions (state, mask, actions) that retention deletes, so a policy's reward
history and counts stay whole; `pruned_decisions` counts what retention took, and
`client_rewards` / `default_rewards` count the rewards by source (what /metrics sums). Filled here
from the decisions rewarded so far.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-16 04:05:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "reward_log",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("policy_id", sa.String(length=36), nullable=False),
        sa.Column("update_version", sa.Integer(), nullable=False),
        sa.Column("reward", sa.Float(), nullable=False),
        sa.Column("source", sa.String(length=16), nullable=False),
        sa.Column("rewarded_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["policy_id"], ["policies.id"], name=op.f("fk_reward_log_policy_id_policies"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_reward_log")),
    )
    op.create_index("ix_reward_log_policy_id_update_version", "reward_log", ["policy_id", "update_version"])
    op.execute(
        "INSERT INTO reward_log (id, policy_id, update_version, reward, source, rewarded_at) "
        "SELECT id, policy_id, update_version, reward, COALESCE(reward_source, 'client'), rewarded_at "
        "FROM decisions WHERE reward IS NOT NULL AND update_version IS NOT NULL AND rewarded_at IS NOT NULL"
    )
    # Retention reads the oldest decisions first: without this it scanned the table every sweep.
    op.create_index("ix_decisions_created_at", "decisions", ["created_at"])
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.add_column(sa.Column("pruned_decisions", sa.Integer(), nullable=False, server_default="0"))
        batch_op.add_column(sa.Column("client_rewards", sa.Integer(), nullable=False, server_default="0"))
        batch_op.add_column(sa.Column("default_rewards", sa.Integer(), nullable=False, server_default="0"))
    op.execute(
        "UPDATE policies SET client_rewards = (SELECT count(*) FROM reward_log "
        "WHERE reward_log.policy_id = policies.id AND reward_log.source = 'client'), "
        "default_rewards = (SELECT count(*) FROM reward_log "
        "WHERE reward_log.policy_id = policies.id AND reward_log.source = 'default')"
    )


def downgrade() -> None:
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.drop_column("default_rewards")
        batch_op.drop_column("client_rewards")
        batch_op.drop_column("pruned_decisions")
    op.drop_index("ix_decisions_created_at", table_name="decisions")
    op.drop_index("ix_reward_log_policy_id_update_version", table_name="reward_log")
    op.drop_table("reward_log")
