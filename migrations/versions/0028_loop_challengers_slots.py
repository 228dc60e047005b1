"""A loop's challengers and its rollback guard read its multi-slot events too: each challenger's
cursor in the loop's multi-slot log (`slot_cursor_time`, `slot_cursor_event`: the `applied_at` and
eventId of the last multi-slot event it read), beside its cursor in the single-slot log, and the
guard's (`loop_rollouts.guard_slot_cursor_time`, `guard_slot_cursor_event`). NULL: none read yet; a
challenger made before this revision starts at the revision's time, as a new one starts at its
creation (the events before it were never its to read); an armed guard's starts where its single-slot one
is. Nothing else changes.

Revision ID: 0028
Revises: 0027
Create Date: 2026-12-25 02:30:00
"""

from collections.abc import Sequence
from datetime import UTC, datetime

import sqlalchemy as sa
from alembic import op

revision: str = "0028"
down_revision: str | None = "0027"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("challengers", schema=None) as batch_op:
        batch_op.add_column(sa.Column("slot_cursor_time", sa.DateTime(timezone=True), nullable=True))
        batch_op.add_column(sa.Column("slot_cursor_event", sa.String(length=256), nullable=True))
    op.add_column(
        "loop_rollouts", sa.Column("guard_slot_cursor_time", sa.DateTime(timezone=True), nullable=True)
    )
    op.add_column("loop_rollouts", sa.Column("guard_slot_cursor_event", sa.String(length=256), nullable=True))
    op.execute(
        "UPDATE loop_rollouts SET guard_slot_cursor_time = guard_cursor_time, "
        "guard_slot_cursor_event = guard_cursor_event"
    )
    challengers = sa.table(
        "challengers",
        sa.column("loop_id", sa.String()),
        sa.column("slot_cursor_time", sa.DateTime(timezone=True)),
        sa.column("slot_cursor_event", sa.String()),
    )
    now = datetime.now(UTC)  # aware: PostgreSQL's timestamptz and SQLite's text both get UTC
    op.get_bind().execute(
        challengers.update()
        .where(challengers.c.loop_id.is_not(None))
        .values(slot_cursor_time=now, slot_cursor_event="")
    )


def downgrade() -> None:
    with op.batch_alter_table("loop_rollouts", schema=None) as batch_op:
        batch_op.drop_column("guard_slot_cursor_event")
        batch_op.drop_column("guard_slot_cursor_time")
    # ALTER TABLE ... DROP COLUMN, not a batch rebuild: on SQLite (foreign keys on, service.db),
    # rebuilding `challengers` drops the old table, which deletes the rows that reference it
    # (challenger_scores, ON DELETE CASCADE: every challenger's score history), as 0018 says.
    op.drop_column("challengers", "slot_cursor_event")
    op.drop_column("challengers", "slot_cursor_time")
