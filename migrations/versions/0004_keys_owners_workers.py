"""api_keys, the owner of every policy and job, and the workers' heartbeats

Rows made before this revision (or with authentication disabled) have no owner: with
PGS_AUTH=disabled they stay visible to the one user; no API key sees them.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-12 16:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "api_keys",
        sa.Column("id", sa.String(length=32), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("secret_sha256", sa.String(length=64), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_api_keys")),
    )
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.add_column(sa.Column("owner_id", sa.String(length=32), nullable=True))
        batch_op.create_foreign_key(
            batch_op.f("fk_policies_owner_id_api_keys"), "api_keys", ["owner_id"], ["id"]
        )
        batch_op.create_index(
            "ix_policies_owner_id_created_at", ["owner_id", "created_at", "id"], unique=False
        )
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("owner_id", sa.String(length=32), nullable=True))
        batch_op.create_foreign_key(batch_op.f("fk_jobs_owner_id_api_keys"), "api_keys", ["owner_id"], ["id"])
        batch_op.create_index("ix_jobs_owner_id_status", ["owner_id", "status"], unique=False)
        batch_op.create_index("ix_jobs_owner_id_created_at", ["owner_id", "created_at", "id"], unique=False)

    op.create_table(
        "workers",
        sa.Column("name", sa.String(length=120), nullable=False),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("current_job_id", sa.String(length=36), nullable=True),
        sa.Column("jobs_done", sa.Integer(), nullable=False),
        sa.PrimaryKeyConstraint("name", name=op.f("pk_workers")),
    )


def downgrade() -> None:
    op.drop_table("workers")
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_index("ix_jobs_owner_id_created_at")
        batch_op.drop_index("ix_jobs_owner_id_status")
        batch_op.drop_constraint(batch_op.f("fk_jobs_owner_id_api_keys"), type_="foreignkey")
        batch_op.drop_column("owner_id")
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.drop_index("ix_policies_owner_id_created_at")
        batch_op.drop_constraint(batch_op.f("fk_policies_owner_id_api_keys"), type_="foreignkey")
        batch_op.drop_column("owner_id")
    op.drop_table("api_keys")
