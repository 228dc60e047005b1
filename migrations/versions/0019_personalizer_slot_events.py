"""Multi-slot rank events (Personalizer's multislot API): one row per event, its slots in JSON

One row holds every slot of an event, so a multi-slot rank is logged by one INSERT: a repeated
eventId is refused whole and a crash leaves all the slots or none.

Revision ID: 0019
Revises: 0018
Create Date: 2026-12-24 20:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0019"
down_revision: str | None = "0018"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "personalizer_slot_events",
        sa.Column("loop_id", sa.String(length=36), nullable=False),
        sa.Column("event_id", sa.String(length=256), nullable=False),
        sa.Column("context", sa.JSON(), nullable=False),
        sa.Column("actions", sa.JSON(), nullable=False),
        sa.Column("slots", sa.JSON(), nullable=False),
        sa.Column("rewards", sa.JSON(), nullable=False),
        sa.Column("learning_mode", sa.String(length=16), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("activated_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("due_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("reward_count", sa.Integer(), nullable=False),
        sa.Column("rewarded_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("applied_at", sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(
            ["loop_id"],
            ["personalizer_loops.id"],
            name=op.f("fk_personalizer_slot_events_loop_id_personalizer_loops"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("loop_id", "event_id", name=op.f("pk_personalizer_slot_events")),
    )
    op.create_index("ix_personalizer_slot_events_open", "personalizer_slot_events", ["applied_at", "due_at"])
    op.create_index(
        "ix_personalizer_slot_events_loop_id_created_at",
        "personalizer_slot_events",
        ["loop_id", "created_at", "event_id"],
    )


def downgrade() -> None:
    op.drop_index("ix_personalizer_slot_events_loop_id_created_at", table_name="personalizer_slot_events")
    op.drop_index("ix_personalizer_slot_events_open", table_name="personalizer_slot_events")
    op.drop_table("personalizer_slot_events")
