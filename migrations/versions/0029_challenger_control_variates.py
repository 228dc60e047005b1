"""A policy's challenger may have the article rule's baseline and reward model, as the policy has:
their settings and state as the policy's columns (`baseline_kind`, `baseline_rate`,
`baseline_value`, `reward_model_kind`, `reward_model_rate`, `reward_model_step`,
`reward_model_weights`), at the policy's defaults (none of either) for every challenger made before
it. An audit event keeps the replaced champion's (`previous_baseline`, `previous_reward_model`,
`previous_reward_model_weights`): NULL for the events before it, whose rollback restores the
learner, floor, theta and state only, as it did. Nothing else changes. A downgrade drops them: a
challenger learns on without its baseline or model, as every challenger did before.

Revision ID: 0029
Revises: 0028
Create Date: 2026-12-25 05:40:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0029"
down_revision: str | None = "0028"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("challengers", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("baseline_kind", sa.String(length=40), nullable=False, server_default="none")
        )
        batch_op.add_column(sa.Column("baseline_rate", sa.Float(), nullable=False, server_default="0.1"))
        batch_op.add_column(sa.Column("baseline_value", sa.Float(), nullable=False, server_default="0"))
        batch_op.add_column(
            sa.Column("reward_model_kind", sa.String(length=40), nullable=False, server_default="none")
        )
        batch_op.add_column(sa.Column("reward_model_rate", sa.Float(), nullable=False, server_default="0.3"))
        batch_op.add_column(
            sa.Column("reward_model_step", sa.String(length=40), nullable=False, server_default="natural")
        )
        batch_op.add_column(sa.Column("reward_model_weights", sa.LargeBinary(), nullable=True))
    with op.batch_alter_table("rollout_events", schema=None) as batch_op:
        batch_op.add_column(sa.Column("previous_baseline", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("previous_reward_model", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("previous_reward_model_weights", sa.LargeBinary(), nullable=True))


def downgrade() -> None:
    # ALTER TABLE ... DROP COLUMN, not a batch rebuild: on SQLite (foreign keys on, service.db),
    # rebuilding `challengers` drops the old table, which deletes the rows that reference it
    # (challenger_scores, ON DELETE CASCADE: every challenger's score history), as 0018 says.
    for column in ("previous_reward_model_weights", "previous_reward_model", "previous_baseline"):
        op.drop_column("rollout_events", column)
    for column in (
        "reward_model_weights", "reward_model_step", "reward_model_rate", "reward_model_kind",
        "baseline_value", "baseline_rate", "baseline_kind",
    ):  # fmt: skip
        op.drop_column("challengers", column)
