"""Safe rollout's scores over time: a row per challenger every so many events, both sides of its
scoreboard (service/rollout/score_history.py, docs/rollout.md). Nothing else changes.

Revision ID: 0025
Revises: 0024
Create Date: 2026-12-24 23:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0025"
down_revision: str | None = "0024"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "challenger_scores",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("challenger_id", sa.String(length=36), nullable=False),
        sa.Column("seq", sa.Integer(), nullable=False),
        sa.Column("log_version", sa.Integer(), nullable=False),
        sa.Column("segment", sa.String(length=36), nullable=False),
        sa.Column("events", sa.Integer(), nullable=False),
        sa.Column("estimate", sa.Float(), nullable=True),
        sa.Column("lower", sa.Float(), nullable=False),
        sa.Column("upper", sa.Float(), nullable=False),
        sa.Column("effective_sample_size", sa.Float(), nullable=False),
        sa.Column("champion_estimate", sa.Float(), nullable=True),
        sa.Column("champion_lower", sa.Float(), nullable=False),
        sa.Column("champion_upper", sa.Float(), nullable=False),
        sa.Column("recorded_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["challenger_id"],
            ["challengers.id"],
            name=op.f("fk_challenger_scores_challenger_id_challengers"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_challenger_scores")),
    )
    op.create_index("ix_challenger_scores_challenger_id_seq", "challenger_scores", ["challenger_id", "seq"])
    op.create_index("ix_challenger_scores_recorded_at", "challenger_scores", ["recorded_at"])


def downgrade() -> None:
    op.drop_index("ix_challenger_scores_recorded_at", table_name="challenger_scores")
    op.drop_index("ix_challenger_scores_challenger_id_seq", table_name="challenger_scores")
    op.drop_table("challenger_scores")
