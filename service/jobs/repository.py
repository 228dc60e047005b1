"""SQL of the jobs domain: the writes of a checkpoint, and the queries of reads."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from sqlalchemy import Connection, Table, bindparam, case, func, select, update
from sqlalchemy.orm import Session

from service.db import utcnow
from service.jobs.models import JobEpoch, TrainingJob
from service.policies.domain import theta_from_bytes, theta_to_bytes
from service.policies.models import Policy
from service.queue.finish import ends_with
from service.queue.models import JobExecution, JobStatus
from service.queue.tables import jobs
from service.rl.reinforce import EpochRecord

history = cast(Table, JobEpoch.__table__)
policies = cast(Table, Policy.__table__)
training_jobs = cast(Table, TrainingJob.__table__)
ENDED = (JobStatus.SUCCEEDED.value, JobStatus.FAILED.value, JobStatus.CANCELLED.value)


def insert_history(conn: Connection, job_id: str, records: Sequence[EpochRecord]) -> None:
    if records:
        conn.execute(
            history.insert(),
            [
                {
                    "job_id": job_id,
                    "epoch": r.epoch,
                    "return": r.return_,
                    "steps": r.steps,
                    "reached": r.reached,
                    "mean_return_10": r.mean_return_10,
                }
                for r in records
            ],
        )


def last_history_epoch(conn: Connection, job_id: str) -> int:
    """The job's last epoch in its history (0 when none)."""
    return int(conn.scalar(select(func.max(history.c.epoch)).where(history.c.job_id == job_id)) or 0)


def write_theta(conn: Connection, policy_id: str, theta: np.ndarray) -> None:
    """The job's latest theta into its policy, one version more, so decisions use it at once.

    Called only in a transaction that has just confirmed the job's lease (the policy is the job's)."""
    conn.execute(
        update(policies)
        .where(policies.c.id == policy_id)
        .values(theta=theta_to_bytes(theta), version=policies.c.version + 1, updated_at=utcnow())
    )


def read_theta(conn: Connection, policy_id: str) -> np.ndarray:
    row = conn.execute(
        select(policies.c.theta, policies.c.n_features, policies.c.heads).where(policies.c.id == policy_id)
    ).one()
    return theta_from_bytes(row.theta, (row.n_features, sum(len(h["actions"]) for h in row.heads)))


def read_training(conn: Connection, job_id: str) -> Any:
    """The training row of a job (policy_id, from_policy_id, seed, elapsed_seconds)."""
    return conn.execute(select(training_jobs).where(training_jobs.c.job_id == job_id)).one()


def write_progress(conn: Connection, job_id: str, values: dict[str, Any]) -> None:
    """The job's figures at a checkpoint (in the transaction whose lease renewal confirmed the job)."""
    conn.execute(update(training_jobs).where(training_jobs.c.job_id == job_id).values(**values))


_RELEASE_POLICY = (
    update(policies)
    .where(
        policies.c.id
        == select(training_jobs.c.policy_id)
        .where(training_jobs.c.job_id == bindparam("job"))
        .scalar_subquery(),
        policies.c.training_job_id == bindparam("job"),
    )
    .values(training_job_id=None)
)


@ends_with(_RELEASE_POLICY)  # on PostgreSQL, inside the statement that ends the job
def release_policy(conn: Connection, job_id: str) -> None:
    """A job ended: its policy takes rewards again (the queue runs this in the job's last transaction).
    Built once: it is on every job's end, and building costs more than running it (queue/claim.py)."""
    conn.execute(_RELEASE_POLICY, {"job": job_id})


@dataclass(frozen=True)
class Durations:
    """Training time of the ended training jobs, as a cumulative histogram."""

    at_most: list[int]  # ended jobs with elapsed_seconds <= each bound, in the bounds' order
    count: int
    total_seconds: float


def durations(conn: Connection, bounds: Sequence[float]) -> Durations:
    """The ended training jobs' training times, for /metrics."""
    elapsed = training_jobs.c.elapsed_seconds
    row = conn.execute(
        select(
            *(func.sum(case((elapsed <= bound, 1), else_=0)) for bound in bounds),
            func.count(),
            func.coalesce(func.sum(elapsed), 0),
        )
        .select_from(training_jobs.join(jobs, jobs.c.id == training_jobs.c.job_id))
        .where(jobs.c.status.in_(ENDED))
    ).one()
    return Durations(
        at_most=[int(c or 0) for c in row[: len(bounds)]],
        count=int(row[-2] or 0),
        total_seconds=float(row[-1] or 0.0),
    )


# Reads, through the ORM session.


def training_of(session: Session, job_ids: list[str]) -> dict[str, TrainingJob]:
    if not job_ids:
        return {}
    return {t.job_id: t for t in session.scalars(select(TrainingJob).where(TrainingJob.job_id.in_(job_ids)))}


def history_points(session: Session, job_id: str, *, since: int = 0) -> list[JobEpoch]:
    return list(
        session.scalars(
            select(JobEpoch).where(JobEpoch.job_id == job_id, JobEpoch.epoch > since).order_by(JobEpoch.epoch)
        )
    )


def executions_of(session: Session, job_id: str) -> list[JobExecution]:
    return list(
        session.scalars(
            select(JobExecution).where(JobExecution.job_id == job_id).order_by(JobExecution.started_at)
        )
    )
