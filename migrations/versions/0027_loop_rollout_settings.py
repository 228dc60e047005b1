"""Safe rollout's settings and rollback guard for Personalizer loops: `loop_rollouts`, a loop's
rule, confidence, reward range and guard (and the guard's state), the columns of `policy_rollouts`
with the guard's cursor in the loop's log (`guard_cursor_time`, `guard_cursor_event`). Every loop
that has challengers gets its row, at the values loops had until now (`lower_vs_upper`, 0.95, the
range [0, 1] widened by what its challengers read, no guard), the widest range of its challengers'
when one had widened its own. And `challenger_scores.log_time`: a loop's point's place on its log
(the `applied_at` of the last event it read; a loop's events carry no version). Nothing else changes.

Revision ID: 0027
Revises: 0026
Create Date: 2026-12-25 02:00:00
"""

from collections.abc import Sequence
from datetime import UTC, datetime

import sqlalchemy as sa
from alembic import op

revision: str = "0027"
down_revision: str | None = "0026"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "loop_rollouts",
        sa.Column("loop_id", sa.String(length=36), nullable=False),
        sa.Column("guard_cursor_time", sa.DateTime(timezone=True), nullable=True),
        sa.Column("guard_cursor_event", sa.String(length=256), nullable=True),
        sa.Column("rule", sa.String(length=16), nullable=False),
        sa.Column("confidence", sa.Float(), nullable=False),
        sa.Column("reward_low", sa.Float(), nullable=False),
        sa.Column("reward_high", sa.Float(), nullable=False),
        sa.Column("reward_range_declared", sa.Boolean(), nullable=False),
        sa.Column("guard_window", sa.Integer(), nullable=True),
        sa.Column("guard_confidence", sa.Float(), nullable=True),
        sa.Column("guard_bound", sa.Float(), nullable=True),
        sa.Column("guard_score", sa.JSON(), nullable=True),
        sa.Column("guard_windows", sa.Integer(), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["loop_id"],
            ["personalizer_loops.id"],
            name=op.f("fk_loop_rollouts_loop_id_personalizer_loops"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("loop_id", name=op.f("pk_loop_rollouts")),
    )
    op.add_column("challenger_scores", sa.Column("log_time", sa.DateTime(timezone=True), nullable=True))
    _backfill()


def _backfill() -> None:
    """A row per loop with challengers, at the settings they were scored under (the widest range)."""
    conn = op.get_bind()
    challengers = sa.table("challengers", sa.column("loop_id", sa.String()), sa.column("score", sa.JSON()))
    rollouts = sa.table(
        "loop_rollouts", sa.column("loop_id", sa.String()), sa.column("rule", sa.String()),
        sa.column("confidence", sa.Float()), sa.column("reward_low", sa.Float()),
        sa.column("reward_high", sa.Float()), sa.column("reward_range_declared", sa.Boolean()),
        sa.column("guard_windows", sa.Integer()), sa.column("updated_at", sa.DateTime(timezone=True)),
    )  # fmt: skip
    ranges: dict[str, tuple[float, float]] = {}
    for loop_id, score in conn.execute(
        sa.select(challengers.c.loop_id, challengers.c.score).where(challengers.c.loop_id.is_not(None))
    ):
        low, high = (score or {}).get("range") or (0.0, 1.0)
        was = ranges.get(loop_id, (low, high))
        ranges[loop_id] = (min(was[0], float(low)), max(was[1], float(high)))
    if ranges:
        now = datetime.now(UTC)  # aware: PostgreSQL's timestamptz and SQLite's text both get UTC
        for loop_id, (low, high) in ranges.items():
            conn.execute(
                rollouts.insert().values(
                    loop_id=loop_id,
                    rule="lower_vs_upper",
                    confidence=0.95,
                    reward_low=low,
                    reward_high=high,
                    reward_range_declared=False,
                    guard_windows=0,
                    updated_at=now,
                )
            )


def downgrade() -> None:
    with op.batch_alter_table("challenger_scores", schema=None) as batch_op:
        batch_op.drop_column("log_time")
    op.drop_table("loop_rollouts")
