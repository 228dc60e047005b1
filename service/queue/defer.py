"""The API side of the queue: defer a job (in the caller's transaction, beside the feature's own
row of it), and cancel one.

A feature that queues a task creates the job here and its own row (training's `training_jobs`,
an evaluation's) in the same transaction, so no job is ever half created.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from service.db import new_id, utcnow
from service.queue.finish import OnEnd
from service.queue.models import ACTIVE, Job, JobStatus
from service.queue.wake import notify


class AlreadyEnded(Exception):
    """A cancel of a job that succeeded or failed: `status` says which."""

    def __init__(self, status: str) -> None:
        super().__init__(status)
        self.status = status


def defer(
    session: Session,
    *,
    task: str,
    payload: dict[str, Any],
    owner_id: str | None = None,
    priority: int = 0,
    max_attempts: int = 3,
    job_id: str | None = None,
) -> Job:
    """Queue a job of `task` with `payload`; claimable once the caller's transaction commits."""
    now = utcnow()
    job = Job(
        id=job_id or new_id(),
        task=task,
        payload=payload,
        owner_id=owner_id,
        status=JobStatus.QUEUED.value,
        priority=priority,
        attempts=0,
        max_attempts=max_attempts,
        run_after=now,
        cancel_requested=False,
        created_at=now,
    )
    session.add(job)
    session.flush()
    notify(session.connection())  # PostgreSQL: an idle worker claims it when this commits
    return job


def cancel(session: Session, job: Job, *, on_end: OnEnd) -> Job:
    """Queued (or abandoned by a dead worker: running with its lease expired): cancelled now, with
    the task's `on_end` in the same transaction. Running: `cancel_requested`, which its worker sees
    at its next renewal (within about a second) and ends the job as cancelled. AlreadyEnded if it
    succeeded or failed; a cancelled job stays as it is."""
    session.refresh(job, with_for_update=session.bind.dialect.name == "postgresql")  # type: ignore[union-attr]
    if job.status == JobStatus.CANCELLED.value:
        return job
    if job.status not in ACTIVE:
        raise AlreadyEnded(job.status)
    now = utcnow()
    abandoned = job.status == JobStatus.RUNNING.value and (job.lease_expires_at or now) < now
    if job.status == JobStatus.QUEUED.value or abandoned:
        job.status = JobStatus.CANCELLED.value
        job.lease_owner = None
        job.lease_expires_at = None
        job.finished_at = now
        session.flush()
        on_end(session.connection(), job.id)
    job.cancel_requested = True
    return job
