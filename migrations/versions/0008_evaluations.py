"""Offline evaluations: a job kind, the evaluations table, and the decisions in log order per policy

`jobs.kind` tells the worker which task runs a job ('training' for every job made before this
revision). The index (policy_id, created_at, id) lets an evaluation read a policy's decisions in
chunks by keyset; it replaces the index on policy_id alone, which is its prefix.

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-16 06:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("kind", sa.String(length=16), nullable=False, server_default="training")
        )
    op.create_table(
        "evaluations",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("policy_id", sa.String(length=36), nullable=False),
        sa.Column("owner_id", sa.String(length=32), nullable=True),
        sa.Column("request", sa.JSON(), nullable=False),
        sa.Column("progress_done", sa.Integer(), nullable=False),
        sa.Column("progress_total", sa.Integer(), nullable=True),
        sa.Column("result", sa.JSON(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["id"], ["jobs.id"], name=op.f("fk_evaluations_id_jobs"), ondelete="CASCADE"),
        sa.ForeignKeyConstraint(
            ["policy_id"], ["policies.id"], name=op.f("fk_evaluations_policy_id_policies"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(["owner_id"], ["api_keys.id"], name=op.f("fk_evaluations_owner_id_api_keys")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_evaluations")),
    )
    op.create_index("ix_evaluations_policy_id_created_at", "evaluations", ["policy_id", "created_at", "id"])
    op.create_index("ix_decisions_policy_id_created_at", "decisions", ["policy_id", "created_at", "id"])
    op.drop_index("ix_decisions_policy_id", table_name="decisions")


def downgrade() -> None:
    op.create_index("ix_decisions_policy_id", "decisions", ["policy_id"])
    op.drop_index("ix_decisions_policy_id_created_at", table_name="decisions")
    op.drop_index("ix_evaluations_policy_id_created_at", table_name="evaluations")
    op.drop_table("evaluations")
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_column("kind")
