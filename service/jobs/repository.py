"""SQL of the jobs domain: the writes of a checkpoint, and the queries of reads."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

from sqlalchemy import Connection, Table, bindparam, case, func, select, update
from sqlalchemy.orm import Session

from service.jobs.models import JobEpoch, TrainingJob
from service.policies import interface as policies
from service.queue.finish import ends_with
from service.queue.models import JobStatus
from service.queue.tables import jobs
from service.rl.reinforce import EpochRecord

history = cast(Table, JobEpoch.__table__)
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


def read_training(conn: Connection, job_id: str) -> Any:
    """The training row of a job (policy_id, from_policy_id, seed, elapsed_seconds)."""
    return conn.execute(select(training_jobs).where(training_jobs.c.job_id == job_id)).one()


def write_progress(conn: Connection, job_id: str, values: dict[str, Any]) -> None:
    """The job's figures at a checkpoint (in the transaction whose lease renewal confirmed the job)."""
    conn.execute(update(training_jobs).where(training_jobs.c.job_id == job_id).values(**values))


_RELEASE_POLICY = policies.release(
    select(training_jobs.c.policy_id).where(training_jobs.c.job_id == bindparam("job")).scalar_subquery()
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
