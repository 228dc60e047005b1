"""Personalizer loops (one per API key) and their rank events

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-16 07:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0012"
down_revision: str | None = "0011"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "personalizer_loops",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("owner", sa.String(length=32), nullable=False),
        sa.Column("bits", sa.Integer(), nullable=False),
        sa.Column("interactions", sa.JSON(), nullable=False),
        sa.Column("learning_rate", sa.Float(), nullable=False),
        sa.Column("objective", sa.String(length=40), nullable=False),
        sa.Column("baseline_kind", sa.String(length=40), nullable=False),
        sa.Column("baseline_rate", sa.Float(), nullable=False),
        sa.Column("baseline_value", sa.Float(), nullable=False),
        sa.Column("exploration_percentage", sa.Float(), nullable=False),
        sa.Column("reward_wait_seconds", sa.Float(), nullable=False),
        sa.Column("default_reward", sa.Float(), nullable=False),
        sa.Column("reward_aggregation", sa.String(length=16), nullable=False),
        sa.Column("learning_mode", sa.String(length=16), nullable=False),
        sa.Column("log_retention_days", sa.Integer(), nullable=False),
        sa.Column("theta", sa.LargeBinary(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("rewards_applied", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("configured_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_personalizer_loops")),
        sa.UniqueConstraint("owner", name=op.f("uq_personalizer_loops_owner")),
    )
    op.create_table(
        "personalizer_events",
        sa.Column("loop_id", sa.String(length=36), nullable=False),
        sa.Column("event_id", sa.String(length=256), nullable=False),
        sa.Column("context", sa.JSON(), nullable=False),
        sa.Column("actions", sa.JSON(), nullable=False),
        sa.Column("excluded", sa.JSON(), nullable=False),
        sa.Column("ranking", sa.JSON(), nullable=False),
        sa.Column("chosen", sa.Integer(), nullable=False),
        sa.Column("probability", sa.Float(), nullable=False),
        sa.Column("min_probability", sa.Float(), nullable=False),
        sa.Column("learning_mode", sa.String(length=16), nullable=False),
        sa.Column("policy_choice", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("activated_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("due_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("reward", sa.Float(), nullable=True),
        sa.Column("reward_count", sa.Integer(), nullable=False),
        sa.Column("rewarded_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("applied_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("applied_reward", sa.Float(), nullable=True),
        sa.Column("reward_source", sa.String(length=16), nullable=True),
        sa.ForeignKeyConstraint(
            ["loop_id"],
            ["personalizer_loops.id"],
            name=op.f("fk_personalizer_events_loop_id_personalizer_loops"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("loop_id", "event_id", name=op.f("pk_personalizer_events")),
    )
    op.create_index("ix_personalizer_events_open", "personalizer_events", ["applied_at", "due_at"])


def downgrade() -> None:
    op.drop_index("ix_personalizer_events_open", table_name="personalizer_events")
    op.drop_table("personalizer_events")
    op.drop_table("personalizer_loops")
