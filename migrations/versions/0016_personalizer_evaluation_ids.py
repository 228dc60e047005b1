"""Personalizer evaluations get the id their client gave (`PUT evaluations/{evaluationId}`), unique per loop

Revision ID: 0016
Revises: 0015
Create Date: 2026-12-16 12:45:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0016"
down_revision: str | None = "0015"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("personalizer_evaluations") as batch:
        batch.add_column(sa.Column("evaluation_id", sa.String(length=256), nullable=True))
    op.execute("UPDATE personalizer_evaluations SET evaluation_id = id")
    with op.batch_alter_table("personalizer_evaluations") as batch:
        batch.alter_column("evaluation_id", existing_type=sa.String(length=256), nullable=False)
        batch.create_unique_constraint("uq_personalizer_evaluations_loop_id", ["loop_id", "evaluation_id"])


def downgrade() -> None:
    with op.batch_alter_table("personalizer_evaluations") as batch:
        batch.drop_constraint("uq_personalizer_evaluations_loop_id", type_="unique")
        batch.drop_column("evaluation_id")
