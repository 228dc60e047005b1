"""SQL of the jobs domain: the writes of a checkpoint, and the queries of reads."""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import numpy as np
from sqlalchemy import Connection, Table, func, select, update
from sqlalchemy.orm import Session

from service.db import utcnow
from service.jobs.models import JobEpoch
from service.policies.domain import theta_from_bytes, theta_to_bytes
from service.policies.models import Policy
from service.queue.models import Job, JobExecution
from service.rl.reinforce import EpochRecord

history = cast(Table, JobEpoch.__table__)
policies = cast(Table, Policy.__table__)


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


def release_policy(conn: Connection, job_id: str, policy_id: str) -> None:
    """A job ended: its policy takes rewards again (the queue runs this in the job's last transaction)."""
    conn.execute(
        update(policies)
        .where(policies.c.id == policy_id, policies.c.training_job_id == job_id)
        .values(training_job_id=None)
    )


# Reads, through the ORM session.


def get_job(session: Session, job_id: str) -> Job | None:
    return session.get(Job, job_id)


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
