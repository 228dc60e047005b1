"""Episodes: client-side episodes, their decisions' steps, and the policies' episode options

A decision may be a step of an episode (`episode_id`, `step`); an episode's end turns its rewards
into one update of its policy (service/policies/episodes.py). Policies made before this revision
get the defaults: returns to go with gamma 1, no baseline, one episode per update.

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-16 06:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0010"
down_revision: str | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.add_column(sa.Column("reward_to_go", sa.Boolean(), nullable=False, server_default=sa.true()))
        batch_op.add_column(sa.Column("gamma", sa.Float(), nullable=False, server_default="1"))
        batch_op.add_column(
            sa.Column("episode_baseline", sa.String(length=16), nullable=False, server_default="none")
        )
        batch_op.add_column(
            sa.Column("trajectories_per_update", sa.Integer(), nullable=False, server_default="1")
        )
        batch_op.add_column(sa.Column("abandoned_episodes", sa.Integer(), nullable=False, server_default="0"))
    op.create_table(
        "episodes",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("policy_id", sa.String(length=36), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("steps", sa.Integer(), nullable=False),
        sa.Column("metadata", sa.JSON(), nullable=True),
        sa.Column("reward_to_go", sa.Boolean(), nullable=True),
        sa.Column("gamma", sa.Float(), nullable=True),
        sa.Column("baseline", sa.String(length=16), nullable=True),
        sa.Column("total_reward", sa.Float(), nullable=True),
        sa.Column("update_version", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("last_activity_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("ended_at", sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(
            ["policy_id"], ["policies.id"], name=op.f("fk_episodes_policy_id_policies"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_episodes")),
    )
    op.create_index("ix_episodes_policy_id_status_ended_at", "episodes", ["policy_id", "status", "ended_at"])
    op.create_index("ix_episodes_status_last_activity_at", "episodes", ["status", "last_activity_at"])
    with op.batch_alter_table("decisions", schema=None) as batch_op:
        batch_op.add_column(sa.Column("episode_id", sa.String(length=36), nullable=True))
        batch_op.add_column(sa.Column("step", sa.Integer(), nullable=True))
        batch_op.create_foreign_key(
            op.f("fk_decisions_episode_id_episodes"), "episodes", ["episode_id"], ["id"], ondelete="CASCADE"
        )
        batch_op.create_index("ix_decisions_episode_id_step", ["episode_id", "step"], unique=True)


def downgrade() -> None:
    with op.batch_alter_table("decisions", schema=None) as batch_op:
        batch_op.drop_index("ix_decisions_episode_id_step")
        batch_op.drop_constraint(op.f("fk_decisions_episode_id_episodes"), type_="foreignkey")
        batch_op.drop_column("step")
        batch_op.drop_column("episode_id")
    op.drop_index("ix_episodes_status_last_activity_at", table_name="episodes")
    op.drop_index("ix_episodes_policy_id_status_ended_at", table_name="episodes")
    op.drop_table("episodes")
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.drop_column("abandoned_episodes")
        batch_op.drop_column("trajectories_per_update")
        batch_op.drop_column("episode_baseline")
        batch_op.drop_column("gamma")
        batch_op.drop_column("reward_to_go")
