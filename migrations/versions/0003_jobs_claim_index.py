"""jobs: the claim's index (status, priority DESC, created_at, id) replaces (status, priority, created_at)

The claim takes, per status, the first row in `priority DESC, created_at, id` order. The old
index had `priority` ascending, so it could not give that order (mixed directions) and the
claim sorted; the new one serves the claim's two branches and every lookup by status the old
one served.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-12 14:40:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_index("ix_jobs_status_priority_created_at")
        batch_op.create_index(
            "ix_jobs_claim", ["status", sa.column("priority").desc(), "created_at", "id"], unique=False
        )


def downgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_index("ix_jobs_claim")
        batch_op.create_index(
            "ix_jobs_status_priority_created_at", ["status", "priority", "created_at"], unique=False
        )
