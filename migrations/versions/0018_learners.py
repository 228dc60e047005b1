"""The learner of a policy and of a Personalizer loop (service/learners.py) and its state

Stored policies and loops keep what they have: each one's learner is written down as the article's rule
(`{"kind": "article", ...}`), the rule they learned by; the state is NULL (the article's rule keeps
none). New policies get the recommended learner unless they ask for the article's; new loops get it.

Revision ID: 0018
Revises: 0017
Create Date: 2026-12-21 21:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0018"
down_revision: str | None = "0017"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# The article's rule as LearnerSpec writes it (the other fields are unused by it), frozen here:
# a migration must not change when the code's defaults do.
ARTICLE = {
    "kind": "article",
    "learning_rate": 0.5,
    "temperature": 10.0,
    "epsilon": 0.05,
    "baseline_rate": 0.1,
}


def upgrade() -> None:
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.add_column(sa.Column("learner", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("learner_state", sa.LargeBinary(), nullable=True))
    with op.batch_alter_table("personalizer_loops", schema=None) as batch_op:
        batch_op.add_column(sa.Column("learner", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("learner_state", sa.LargeBinary(), nullable=True))
    for table in ("policies", "personalizer_loops"):  # the JSON type serialises the dict
        op.execute(sa.table(table, sa.column("learner", sa.JSON())).update().values(learner=ARTICLE))


def downgrade() -> None:
    # ALTER TABLE ... DROP COLUMN, not a batch rebuild: on SQLite, rebuilding `policies` (or the
    # loops) would delete the rows that reference it (ON DELETE CASCADE). SQLite has it since 3.35.
    for table in ("personalizer_loops", "policies"):
        op.drop_column(table, "learner_state")
        op.drop_column(table, "learner")
