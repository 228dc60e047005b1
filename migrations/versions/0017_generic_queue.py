"""A generic queue: a job is a task name and a JSON payload; training keeps its figures in its own table

`jobs` loses every training column (policy_id, from_policy_id, environment, seed, epochs,
progress_epoch, mean_return_10, elapsed_seconds, checkpointed_at) and `kind`, `config`; it gains
`task` (the old kind), `payload` (the old config) and `result` (an evaluation's, moved from
`evaluations.result`). The training columns move to `training_jobs`, one row per training job.
Personalizer's evaluations become jobs of the task `personalizer_evaluation` with the evaluation's
id: their status (pending: queued, completed: succeeded, failed: failed), result and error move to
their job, and their own claim columns go. Every job, its executions and its history are kept, and
the downgrade puts each back where it was.

SQLite rebuilds a table to drop a column, and dropping the old `jobs` with foreign keys on deletes
its children by cascade (job_executions, job_history, evaluations, training_jobs): `_children_kept`
copies them aside and back around each rebuild of `jobs`.

Revision ID: 0017
Revises: 0016
Create Date: 2026-12-21 21:00:00
"""

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import sqlalchemy as sa
from alembic import op

revision: str = "0017"
down_revision: str | None = "0016"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

TRAINING_COLUMNS = (
    "policy_id", "from_policy_id", "environment", "seed", "epochs",
    "progress_epoch", "mean_return_10", "elapsed_seconds", "checkpointed_at",
)  # fmt: skip
PERSONALIZER_TASK = "personalizer_evaluation"
PERSONALIZER_STATUS = {"pending": "queued", "completed": "succeeded", "failed": "failed"}
JOB_CHILDREN = ("job_executions", "job_history", "evaluations")

jobs = sa.table(
    "jobs",
    sa.column("id", sa.String()),
    sa.column("task", sa.String()),
    sa.column("payload", sa.JSON()),
    sa.column("owner_id", sa.String()),
    sa.column("status", sa.String()),
    sa.column("priority", sa.Integer()),
    sa.column("attempts", sa.Integer()),
    sa.column("max_attempts", sa.Integer()),
    sa.column("run_after", sa.DateTime(timezone=True)),
    sa.column("cancel_requested", sa.Boolean()),
    sa.column("result", sa.JSON()),
    sa.column("error", sa.Text()),
    sa.column("created_at", sa.DateTime(timezone=True)),
    sa.column("started_at", sa.DateTime(timezone=True)),
    sa.column("finished_at", sa.DateTime(timezone=True)),
    sa.column("seed", sa.BigInteger()),
)
personalizer = sa.table(
    "personalizer_evaluations",
    sa.column("id", sa.String()),
    sa.column("status", sa.String()),
    sa.column("result", sa.JSON()),
    sa.column("error", sa.Text()),
    sa.column("created_at", sa.DateTime(timezone=True)),
    sa.column("claimed_at", sa.DateTime(timezone=True)),
    sa.column("finished_at", sa.DateTime(timezone=True)),
)
evaluations = sa.table("evaluations", sa.column("id", sa.String()), sa.column("request", sa.JSON()))


@contextmanager
def _children_kept(tables: Sequence[str]) -> Iterator[None]:
    """SQLite: the rows of `tables` survive a rebuild of the table they reference."""
    if op.get_bind().dialect.name != "sqlite":
        yield
        return
    for table in tables:
        op.execute(f"CREATE TEMP TABLE kept_{table} AS SELECT * FROM {table}")
    yield
    for table in tables:
        op.execute(f"DELETE FROM {table}")
        op.execute(f"INSERT INTO {table} SELECT * FROM kept_{table}")
        op.execute(f"DROP TABLE kept_{table}")


def upgrade() -> None:
    op.create_table(
        "training_jobs",
        sa.Column("job_id", sa.String(length=36), nullable=False),
        sa.Column("policy_id", sa.String(length=36), nullable=False),
        sa.Column("from_policy_id", sa.String(length=36), nullable=True),
        sa.Column("environment", sa.String(length=40), nullable=False),
        sa.Column("seed", sa.BigInteger(), nullable=False),
        sa.Column("epochs", sa.Integer(), nullable=False),
        sa.Column("progress_epoch", sa.Integer(), nullable=False),
        sa.Column("mean_return_10", sa.Float(), nullable=True),
        sa.Column("elapsed_seconds", sa.Float(), nullable=False),
        sa.Column("checkpointed_at", sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(
            ["job_id"], ["jobs.id"], name=op.f("fk_training_jobs_job_id_jobs"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["policy_id"],
            ["policies.id"],
            name=op.f("fk_training_jobs_policy_id_policies"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("job_id", name=op.f("pk_training_jobs")),
    )
    op.create_index(op.f("ix_training_jobs_policy_id"), "training_jobs", ["policy_id"])
    columns = ", ".join(TRAINING_COLUMNS)
    op.execute(
        f"INSERT INTO training_jobs (job_id, {columns}) "
        f"SELECT id, {columns} FROM jobs WHERE kind = 'training'"
    )
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("task", sa.String(length=40), nullable=True))
        batch.add_column(sa.Column("payload", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("result", sa.JSON(), nullable=True))
    op.execute("UPDATE jobs SET task = kind, payload = config")
    op.execute(
        "UPDATE jobs SET result = (SELECT e.result FROM evaluations e WHERE e.id = jobs.id) "
        "WHERE kind = 'evaluation'"
    )
    with _children_kept((*JOB_CHILDREN, "training_jobs")), op.batch_alter_table("jobs") as batch:
        batch.alter_column("task", existing_type=sa.String(length=40), nullable=False)
        batch.alter_column("payload", existing_type=sa.JSON(), nullable=False)
        batch.drop_index("ix_jobs_policy_id")
        batch.drop_constraint("fk_jobs_policy_id_policies", type_="foreignkey")
        for column in (*TRAINING_COLUMNS, "kind", "config"):
            batch.drop_column(column)
    with op.batch_alter_table("evaluations") as batch:
        batch.drop_column("result")

    # Personalizer's evaluations: each becomes the job of the same id, in the status it had.
    conn = op.get_bind()
    rows = conn.execute(sa.select(personalizer)).all()
    if rows:
        conn.execute(
            jobs.insert(),
            [
                {
                    "id": r.id,
                    "task": PERSONALIZER_TASK,
                    "payload": {},
                    "owner_id": None,
                    "status": PERSONALIZER_STATUS.get(r.status, "failed"),
                    "priority": 0,
                    "attempts": 0 if r.status == "pending" else 1,
                    "max_attempts": 3,
                    "run_after": r.created_at,
                    "cancel_requested": False,
                    "result": r.result,
                    "error": r.error,
                    "created_at": r.created_at,
                    "started_at": r.claimed_at or (r.finished_at if r.status != "pending" else None),
                    "finished_at": r.finished_at if r.status != "pending" else None,
                }
                for r in rows
            ],
        )
    op.drop_index("ix_personalizer_evaluations_status", table_name="personalizer_evaluations")
    with op.batch_alter_table("personalizer_evaluations") as batch:
        for column in ("status", "result", "error", "claimed_at", "finished_at"):
            batch.drop_column(column)
        batch.create_foreign_key(
            "fk_personalizer_evaluations_id_jobs", "jobs", ["id"], ["id"], ondelete="CASCADE"
        )


def downgrade() -> None:
    # Personalizer's evaluations take their status, result and error back; their jobs go.
    with op.batch_alter_table("personalizer_evaluations") as batch:
        batch.drop_constraint("fk_personalizer_evaluations_id_jobs", type_="foreignkey")
        batch.add_column(sa.Column("status", sa.String(length=16), nullable=True))
        batch.add_column(sa.Column("result", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("error", sa.Text(), nullable=True))
        batch.add_column(sa.Column("claimed_at", sa.DateTime(timezone=True), nullable=True))
        batch.add_column(sa.Column("finished_at", sa.DateTime(timezone=True), nullable=True))
    of_job = "FROM jobs j WHERE j.id = personalizer_evaluations.id"
    op.execute(
        "UPDATE personalizer_evaluations SET "
        f"status = (SELECT CASE j.status WHEN 'succeeded' THEN 'completed' WHEN 'failed' THEN 'failed' "
        f"WHEN 'cancelled' THEN 'failed' ELSE 'pending' END {of_job}), "
        f"result = (SELECT j.result {of_job}), error = (SELECT j.error {of_job}), "
        f"finished_at = (SELECT CASE WHEN j.status IN ('succeeded', 'failed', 'cancelled') "
        f"THEN j.finished_at END {of_job})"
    )
    op.execute("UPDATE personalizer_evaluations SET status = 'failed' WHERE status IS NULL")
    with op.batch_alter_table("personalizer_evaluations") as batch:
        batch.alter_column("status", existing_type=sa.String(length=16), nullable=False)
    op.create_index(
        "ix_personalizer_evaluations_status", "personalizer_evaluations", ["status", "claimed_at"]
    )
    op.execute(
        f"DELETE FROM job_executions WHERE job_id IN (SELECT id FROM jobs WHERE task = '{PERSONALIZER_TASK}')"
    )
    op.execute(f"DELETE FROM jobs WHERE task = '{PERSONALIZER_TASK}'")

    with op.batch_alter_table("evaluations") as batch:
        batch.add_column(sa.Column("result", sa.JSON(), nullable=True))
    op.execute("UPDATE evaluations SET result = (SELECT j.result FROM jobs j WHERE j.id = evaluations.id)")

    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("kind", sa.String(length=16), nullable=False, server_default="training"))
        batch.add_column(sa.Column("config", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("policy_id", sa.String(length=36), nullable=True))
        batch.add_column(sa.Column("from_policy_id", sa.String(length=36), nullable=True))
        batch.add_column(sa.Column("environment", sa.String(length=40), nullable=True))
        batch.add_column(sa.Column("seed", sa.BigInteger(), nullable=True))
        batch.add_column(sa.Column("epochs", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("progress_epoch", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("mean_return_10", sa.Float(), nullable=True))
        batch.add_column(sa.Column("elapsed_seconds", sa.Float(), nullable=True))
        batch.add_column(sa.Column("checkpointed_at", sa.DateTime(timezone=True), nullable=True))
    op.execute("UPDATE jobs SET kind = task, config = payload")
    sets = ", ".join(
        f"{c} = (SELECT t.{c} FROM training_jobs t WHERE t.job_id = jobs.id)" for c in TRAINING_COLUMNS
    )
    op.execute(f"UPDATE jobs SET {sets} WHERE task = 'training'")
    # An evaluation's job held its policy, its seed (also in its request) and dummy training figures.
    op.execute(
        "UPDATE jobs SET policy_id = (SELECT e.policy_id FROM evaluations e WHERE e.id = jobs.id), "
        "environment = 'logged_decisions', epochs = 0, progress_epoch = 0, elapsed_seconds = 0 "
        "WHERE task = 'evaluation'"
    )
    conn = op.get_bind()
    # Jobs that lost their own row (their policy was deleted) were deleted with it before.
    op.execute("DELETE FROM jobs WHERE policy_id IS NULL")
    seeds = [{"job": r.id, "seed": int(r.request["seed"])} for r in conn.execute(sa.select(evaluations))]
    if seeds:
        conn.execute(
            sa.update(jobs).where(jobs.c.id == sa.bindparam("job")).values(seed=sa.bindparam("seed")), seeds
        )
    with _children_kept(JOB_CHILDREN), op.batch_alter_table("jobs") as batch:
        for column, type_ in (
            ("config", sa.JSON()), ("policy_id", sa.String(length=36)), ("environment", sa.String(length=40)),
            ("seed", sa.BigInteger()), ("epochs", sa.Integer()), ("progress_epoch", sa.Integer()),
            ("elapsed_seconds", sa.Float()),
        ):  # fmt: skip
            batch.alter_column(column, existing_type=type_, nullable=False)
        batch.create_foreign_key(
            "fk_jobs_policy_id_policies", "policies", ["policy_id"], ["id"], ondelete="CASCADE"
        )
        batch.create_index("ix_jobs_policy_id", ["policy_id"])
        for column in ("task", "payload", "result"):
            batch.drop_column(column)
    op.drop_index(op.f("ix_training_jobs_policy_id"), table_name="training_jobs")
    op.drop_table("training_jobs")
