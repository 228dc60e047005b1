"""A policy's challenger of the article's learner may have its own learning rate (the rule's alpha,
`challengers.learning_rate`), which its promotion installs as the policy's; an audit event keeps
the replaced champion's (`rollout_events.previous_learning_rate`). Both are NULL for the rows
before it: a challenger made before learns with its champion's alpha, as it did, and a promotion
of it keeps the policy's; an event's rollback keeps the policy's alpha, as it did. Nothing else
changes. A downgrade drops them: every article challenger learns with its champion's alpha again.

Revision ID: 0030
Revises: 0029
Create Date: 2026-12-25 06:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0030"
down_revision: str | None = "0029"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("challengers", schema=None) as batch_op:
        batch_op.add_column(sa.Column("learning_rate", sa.Float(), nullable=True))
    with op.batch_alter_table("rollout_events", schema=None) as batch_op:
        batch_op.add_column(sa.Column("previous_learning_rate", sa.Float(), nullable=True))


def downgrade() -> None:
    # ALTER TABLE ... DROP COLUMN, not a batch rebuild: on SQLite (foreign keys on, service.db),
    # rebuilding `challengers` drops the old table, which deletes the rows that reference it
    # (challenger_scores, ON DELETE CASCADE: every challenger's score history), as 0018 says.
    op.drop_column("rollout_events", "previous_learning_rate")
    op.drop_column("challengers", "learning_rate")
