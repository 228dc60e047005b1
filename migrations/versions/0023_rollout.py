"""Safe rollout: challengers, the policies' rollout settings and guard, and the audit log of
promotions and rollbacks (service/rollout, docs/rollout.md). Nothing of the decisions changes: the
challengers' chore reads the reward log by its index (policy_id, update_version).

Revision ID: 0023
Revises: 0022
Create Date: 2026-12-24 21:10:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0023"
down_revision: str | None = "0022"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

def _policy_fk(table: str) -> sa.ForeignKeyConstraint:
    return sa.ForeignKeyConstraint(
        ["policy_id"], ["policies.id"], name=op.f(f"fk_{table}_policy_id_policies"), ondelete="CASCADE"
    )


def upgrade() -> None:
    op.create_table(
        "challengers",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("policy_id", sa.String(length=36), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=True),
        sa.Column("learner", sa.JSON(), nullable=False),
        sa.Column("min_probability", sa.Float(), nullable=False),
        sa.Column("theta", sa.LargeBinary(), nullable=False),
        sa.Column("learner_state", sa.LargeBinary(), nullable=True),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("auto_promote", sa.Boolean(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("cursor_version", sa.Integer(), nullable=True),
        sa.Column("cursor_id", sa.String(length=36), nullable=True),
        sa.Column("learned", sa.Integer(), nullable=False),
        sa.Column("score", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        _policy_fk("challengers"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_challengers")),
    )
    op.create_index("ix_challengers_policy_id_status", "challengers", ["policy_id", "status"])
    op.create_table(
        "policy_rollouts",
        sa.Column("policy_id", sa.String(length=36), nullable=False),
        sa.Column("rule", sa.String(length=16), nullable=False),
        sa.Column("confidence", sa.Float(), nullable=False),
        sa.Column("reward_low", sa.Float(), nullable=False),
        sa.Column("reward_high", sa.Float(), nullable=False),
        sa.Column("reward_range_declared", sa.Boolean(), nullable=False),
        sa.Column("guard_window", sa.Integer(), nullable=True),
        sa.Column("guard_confidence", sa.Float(), nullable=True),
        sa.Column("guard_bound", sa.Float(), nullable=True),
        sa.Column("guard_cursor_version", sa.Integer(), nullable=True),
        sa.Column("guard_cursor_id", sa.String(length=36), nullable=True),
        sa.Column("guard_score", sa.JSON(), nullable=True),
        sa.Column("guard_windows", sa.Integer(), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        _policy_fk("policy_rollouts"),
        sa.PrimaryKeyConstraint("policy_id", name=op.f("pk_policy_rollouts")),
    )
    op.create_table(
        "rollout_events",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("policy_id", sa.String(length=36), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("trigger", sa.String(length=16), nullable=False),
        sa.Column("actor", sa.String(length=80), nullable=False),
        sa.Column("challenger_id", sa.String(length=36), nullable=True),
        sa.Column("from_version", sa.Integer(), nullable=False),
        sa.Column("to_version", sa.Integer(), nullable=False),
        sa.Column("details", sa.JSON(), nullable=False),
        sa.Column("previous_learner", sa.JSON(), nullable=True),
        sa.Column("previous_min_probability", sa.Float(), nullable=False),
        sa.Column("previous_theta", sa.LargeBinary(), nullable=False),
        sa.Column("previous_learner_state", sa.LargeBinary(), nullable=True),
        sa.Column("previous_lower", sa.Float(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        _policy_fk("rollout_events"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_rollout_events")),
    )
    op.create_index(
        "ix_rollout_events_policy_id_created_at", "rollout_events", ["policy_id", "created_at", "id"]
    )


def downgrade() -> None:
    op.drop_table("rollout_events")
    op.drop_table("policy_rollouts")
    op.drop_index("ix_challengers_policy_id_status", table_name="challengers")
    op.drop_table("challengers")
