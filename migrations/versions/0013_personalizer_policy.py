"""Personalizer loops keep their learning settings' name and the Vowpal Wabbit arguments not honoured

Revision ID: 0013
Revises: 0012
Create Date: 2026-12-16 09:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0013"
down_revision: str | None = "0012"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("personalizer_loops") as batch:
        batch.add_column(sa.Column("policy_name", sa.String(length=256), nullable=True))
        batch.add_column(sa.Column("policy_extra", sa.String(length=1024), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("personalizer_loops") as batch:
        batch.drop_column("policy_extra")
        batch.drop_column("policy_name")
