"""Safe rollout for Personalizer loops: the audit log of promotions and rollbacks holds a loop's
events beside a policy's (service/personalizer/rollout.py, docs/rollout.md). An event belongs to a
policy or to a loop (`loop_id`, exactly one of the two), and a loop's event keeps the replaced
settings (`previous_settings`: bits, interactions, learner, exploration, ...) where a policy's keeps
its learner and floor, so `previous_min_probability` is null for a loop's.

Revision ID: 0026
Revises: 0023
Create Date: 2026-12-24 23:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0026"
down_revision: str | None = "0023"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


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


def downgrade() -> None:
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
