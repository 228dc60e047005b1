"""Decisions: no index entry for what every lone decision leaves empty

A decision's row was entered in five secondary indexes as it was written. Two of them held an
entry for every decision whose column was NULL, which is what nothing ever looks up:

* `ix_decisions_policy_id_update_version`: no statement reads decisions by their update since the
  reward history moved to `reward_log` (revision 0007, with its own index): dropped.
* `ix_decisions_episode_id_step`: only an episode's steps are read by it (`episode_id IN (...)`,
  and the foreign key's cascade from an episode, both of which imply a non-NULL episode_id), and
  NULLs never collide in a unique index: it is now partial, `WHERE episode_id IS NOT NULL`.

With both changes a batch decision's row writes 817 bytes of SQLite's WAL instead of 1,010 (19 %
less for each commit to fsync: bench/decision_wal.py, which migrates to 0014 and to head in one
run); its CPU is the same (bench/batch_cpu.py, alternated: 10.1-12.2 us a decision either way).

Revision ID: 0015
Revises: 0014
Create Date: 2026-12-16 12:50:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0015"
down_revision: str | None = "0014"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

STEPS_WHERE = sa.text("episode_id IS NOT NULL")


def upgrade() -> None:
    op.drop_index("ix_decisions_policy_id_update_version", table_name="decisions")
    op.drop_index("ix_decisions_episode_id_step", table_name="decisions")
    op.create_index(
        "ix_decisions_episode_id_step",
        "decisions",
        ["episode_id", "step"],
        unique=True,
        postgresql_where=STEPS_WHERE,
        sqlite_where=STEPS_WHERE,
    )


def downgrade() -> None:
    op.drop_index("ix_decisions_episode_id_step", table_name="decisions")
    op.create_index("ix_decisions_episode_id_step", "decisions", ["episode_id", "step"], unique=True)
    op.create_index("ix_decisions_policy_id_update_version", "decisions", ["policy_id", "update_version"])
