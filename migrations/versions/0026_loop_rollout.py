"""Safe rollout for Personalizer loops: the audit log of promotions and rollbacks holds a loop's
events beside a policy's, and a loop has challengers (service/personalizer/rollout.py and
challengers.py, docs/rollout.md). An event or a challenger belongs to a policy or to a loop
(`loop_id`, exactly one of the two). A loop's event keeps the replaced settings
(`previous_settings`: bits, interactions, learner, exploration, ...) where a policy's keeps its
learner and floor, so `previous_min_probability` is null for a loop's. A loop's challenger keeps its
Personalizer `arguments`, the loop settings they give (`settings`) and its cursor in the loop's log
(`cursor_time`, `cursor_event`: rank event ids are longer than a decision's). A loop's
`auto_optimization` is Personalizer's `isAutoOptimizationEnabled`.

Revision ID: 0026
Revises: 0025
Create Date: 2026-12-24 23:30:00
"""

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import sqlalchemy as sa
from alembic import op

revision: str = "0026"
down_revision: str | None = "0025"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


@contextmanager
def _scores_kept() -> Iterator[None]:
    """Around SQLite's batch rebuild of `challengers` (its constraints need one): dropping the old
    table deletes the rows that reference it (foreign keys on, service.db), the score history of
    0025 (challenger_scores, ON DELETE CASCADE). The rows are kept aside and put back; the
    challengers' ids are the same in the new table. PostgreSQL alters the table in place."""
    sqlite = op.get_bind().dialect.name == "sqlite"
    if sqlite:
        op.execute("CREATE TEMPORARY TABLE kept_challenger_scores AS SELECT * FROM challenger_scores")
    yield
    if sqlite:
        op.execute("INSERT INTO challenger_scores SELECT * FROM kept_challenger_scores")
        op.execute("DROP TABLE kept_challenger_scores")


def upgrade() -> None:
    with op.batch_alter_table("rollout_events", schema=None) as batch_op:
        batch_op.add_column(sa.Column("loop_id", sa.String(length=36), nullable=True))
        batch_op.add_column(sa.Column("previous_settings", sa.JSON(), nullable=True))
        batch_op.alter_column("policy_id", existing_type=sa.String(length=36), nullable=True)
        batch_op.alter_column("previous_min_probability", existing_type=sa.Float(), nullable=True)
        batch_op.create_foreign_key(
            batch_op.f("fk_rollout_events_loop_id_personalizer_loops"), "personalizer_loops", ["loop_id"],
            ["id"], ondelete="CASCADE",
        )  # fmt: skip
        batch_op.create_check_constraint(
            batch_op.f("ck_rollout_events_one_owner"), "(policy_id IS NULL) <> (loop_id IS NULL)"
        )
    op.create_index("ix_rollout_events_loop_id_created_at", "rollout_events", ["loop_id", "created_at", "id"])
    with _scores_kept(), op.batch_alter_table("challengers", schema=None) as batch_op:
        batch_op.add_column(sa.Column("loop_id", sa.String(length=36), nullable=True))
        batch_op.add_column(sa.Column("arguments", sa.String(length=1024), nullable=True))
        batch_op.add_column(sa.Column("settings", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("cursor_time", sa.DateTime(timezone=True), nullable=True))
        batch_op.add_column(sa.Column("cursor_event", sa.String(length=256), nullable=True))
        batch_op.alter_column("policy_id", existing_type=sa.String(length=36), nullable=True)
        batch_op.create_foreign_key(
            batch_op.f("fk_challengers_loop_id_personalizer_loops"), "personalizer_loops", ["loop_id"],
            ["id"], ondelete="CASCADE",
        )  # fmt: skip
        batch_op.create_check_constraint(
            batch_op.f("ck_challengers_one_owner"), "(policy_id IS NULL) <> (loop_id IS NULL)"
        )
    op.create_index("ix_challengers_loop_id_status", "challengers", ["loop_id", "status"])
    # ALTER TABLE ... ADD/DROP COLUMN, never a batch rebuild of the loops: on SQLite, rebuilding them
    # would delete every row that references them (ON DELETE CASCADE), as 0018 says. (Rebuilding
    # `rollout_events` is safe: no table references it; `challengers`: _scores_kept.)
    op.add_column(
        "personalizer_loops",
        sa.Column("auto_optimization", sa.Boolean(), nullable=False, server_default=sa.false()),
    )


def downgrade() -> None:
    op.drop_column("personalizer_loops", "auto_optimization")
    op.drop_index("ix_challengers_loop_id_status", table_name="challengers")
    op.execute("DELETE FROM challengers WHERE loop_id IS NOT NULL")
    with _scores_kept(), op.batch_alter_table("challengers", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("ck_challengers_one_owner"), type_="check")
        batch_op.drop_constraint(batch_op.f("fk_challengers_loop_id_personalizer_loops"), type_="foreignkey")
        batch_op.alter_column("policy_id", existing_type=sa.String(length=36), nullable=False)
        for column in ("cursor_event", "cursor_time", "settings", "arguments", "loop_id"):
            batch_op.drop_column(column)
    op.drop_index("ix_rollout_events_loop_id_created_at", table_name="rollout_events")
    op.execute("DELETE FROM rollout_events WHERE loop_id IS NOT NULL")
    with op.batch_alter_table("rollout_events", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("ck_rollout_events_one_owner"), type_="check")
        batch_op.drop_constraint(
            batch_op.f("fk_rollout_events_loop_id_personalizer_loops"), type_="foreignkey"
        )
        batch_op.alter_column("previous_min_probability", existing_type=sa.Float(), nullable=False)
        batch_op.alter_column("policy_id", existing_type=sa.String(length=36), nullable=False)
        batch_op.drop_column("previous_settings")
        batch_op.drop_column("loop_id")
