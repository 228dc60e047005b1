"""Personalizer administration: the model's creation time, the log's time index, evaluations

Revision ID: 0014
Revises: 0013
Create Date: 2026-12-16 10:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0014"
down_revision: str | None = "0013"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("personalizer_loops") as batch:
        batch.add_column(sa.Column("model_created_at", sa.DateTime(timezone=True), nullable=True))
    op.create_index(
        "ix_personalizer_events_loop_id_created_at",
        "personalizer_events",
        ["loop_id", "created_at", "event_id"],
    )
    op.create_table(
        "personalizer_evaluations",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("loop_id", sa.String(length=36), nullable=False),
        sa.Column("name", sa.String(length=256), nullable=False),
        sa.Column("start_time", sa.DateTime(timezone=True), nullable=False),
        sa.Column("end_time", sa.DateTime(timezone=True), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("request", sa.JSON(), nullable=False),
        sa.Column("result", sa.JSON(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("claimed_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("finished_at", sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(
            ["loop_id"],
            ["personalizer_loops.id"],
            name=op.f("fk_personalizer_evaluations_loop_id_personalizer_loops"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_personalizer_evaluations")),
    )
    op.create_index(
        "ix_personalizer_evaluations_loop_id_created_at",
        "personalizer_evaluations",
        ["loop_id", "created_at"],
    )
    op.create_index(
        "ix_personalizer_evaluations_status", "personalizer_evaluations", ["status", "claimed_at"]
    )


def downgrade() -> None:
    op.drop_index("ix_personalizer_evaluations_status", table_name="personalizer_evaluations")
    op.drop_index("ix_personalizer_evaluations_loop_id_created_at", table_name="personalizer_evaluations")
    op.drop_table("personalizer_evaluations")
    op.drop_index("ix_personalizer_events_loop_id_created_at", table_name="personalizer_events")
    with op.batch_alter_table("personalizer_loops") as batch:
        batch.drop_column("model_created_at")
