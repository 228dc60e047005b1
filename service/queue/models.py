"""The queue's tables: the job (a task name, its JSON payload, its status and result, and the
queue's bookkeeping), its executions (one per claim), and the live workers; and the job's status.

Nothing here names a domain (the procrastinate and River pattern): a feature that queues jobs keeps
its own columns in its own table, keyed by the job's id (training's `training_jobs`, the
evaluations' `evaluations` and `personalizer_evaluations`), and registers the task that works them
(service/tasks.py).
"""

from __future__ import annotations

from datetime import datetime
from enum import StrEnum
from typing import Any

from sqlalchemy import JSON, Boolean, ForeignKey, Index, Integer, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, UTCDateTime, new_id, utcnow


class JobStatus(StrEnum):
    QUEUED = "queued"  # waiting to be claimed (new, released at shutdown, or retrying after run_after)
    RUNNING = "running"  # claimed by a worker holding its lease (claimable again once that expires)
    SUCCEEDED = "succeeded"  # the task finished its work; `result` holds what it returns, if anything
    FAILED = "failed"  # the task gave up, or failed on every one of max_attempts; `error` says why
    CANCELLED = "cancelled"  # cancelled by a client; what the task wrote so far is kept


ACTIVE = (JobStatus.QUEUED.value, JobStatus.RUNNING.value)


class Job(Base):
    """A job: which task runs it, with what, where it stands, and its queue entry.

    `checkpoint` is the task's own state, written under the lease with the renewal that carries it,
    so a job claimed again (its worker died) resumes from there.
    """

    __tablename__ = "jobs"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    # The registered task that works it (service/tasks.py); a worker that does not know it fails it.
    task: Mapped[str] = mapped_column(String(40))
    payload: Mapped[dict[str, Any]] = mapped_column(JSON)
    # The API key that queued it (None: authentication disabled), for per-key lists and limits.
    owner_id: Mapped[str | None] = mapped_column(ForeignKey("api_keys.id"))
    status: Mapped[str] = mapped_column(String(16), default=JobStatus.QUEUED.value)
    priority: Mapped[int] = mapped_column(Integer, default=0)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    # A unique token per claim (one execution); every write of a worker is conditional on it.
    lease_owner: Mapped[str | None] = mapped_column(String(120))
    lease_expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    run_after: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    checkpoint: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime())

    __table_args__ = (
        Index("ix_jobs_created_at_id", "created_at", "id"),
        # Per-owner lists, and the count of a key's active jobs behind the per-key limit.
        Index("ix_jobs_owner_id_status", "owner_id", "status"),
        Index("ix_jobs_owner_id_created_at", "owner_id", "created_at", "id"),
    )


# The claim's order within each status (service/queue/claim.py): one range per kind of claimable
# job, read in order, so a claim stops at the first due row instead of sorting the table.
Index("ix_jobs_claim", Job.status, Job.priority.desc(), Job.created_at, Job.id)


class JobExecution(Base):
    """One claim of a job by a worker: who, which attempt, when, and how long its lease ran."""

    __tablename__ = "job_executions"

    id: Mapped[str] = mapped_column(String(120), primary_key=True)  # the lease token
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    worker: Mapped[str] = mapped_column(String(120))
    attempt: Mapped[int] = mapped_column(Integer)
    started_at: Mapped[datetime] = mapped_column(UTCDateTime())
    # Renewed with the job's lease, so it is the last moment this execution held the job.
    lease_expires_at: Mapped[datetime] = mapped_column(UTCDateTime())
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    outcome: Mapped[str | None] = mapped_column(String(40))


class WorkerRecord(Base):
    """A live worker process, as it last reported itself (heartbeat every third of a lease).

    A worker removes its row when it stops cleanly; a killed one leaves its row with an old
    heartbeat, which /metrics shows as not alive, and which the next worker to start removes
    once it is a day old."""

    __tablename__ = "workers"

    name: Mapped[str] = mapped_column(String(120), primary_key=True)
    started_at: Mapped[datetime] = mapped_column(UTCDateTime())
    heartbeat_at: Mapped[datetime] = mapped_column(UTCDateTime())
    current_job_id: Mapped[str | None] = mapped_column(String(36))
    jobs_done: Mapped[int] = mapped_column(Integer, default=0)
