"""How each decision's action was taken (`decisions.mode`: "sample" or "greedy"), and from now on a
greedy decision's `probability` is its true propensity, 1

Before this revision a greedy decision stored its action's probability under the sampling
distribution, and nothing said which decisions were greedy. Those rows cannot be told apart now:
their mode stays NULL ("made before the mode was recorded"), and offline evaluation weighs them by
their stored probability, as it always did (docs/evaluation.md, "Greedy decisions in the log").

Revision ID: 0022
Revises: 0019
Create Date: 2026-12-24 20:45:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0022"
down_revision: str | None = "0019"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # A plain ADD COLUMN (nullable, no default): no table rebuild on SQLite, which would cascade
    # to the reward log's rows, and no rewrite of the decisions on PostgreSQL.
    op.add_column("decisions", sa.Column("mode", sa.String(length=6), nullable=True))


def downgrade() -> None:
    op.drop_column("decisions", "mode")
