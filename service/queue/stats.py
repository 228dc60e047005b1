"""The queue's figures for /metrics, read with a handful of aggregate queries at each scrape."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import Connection, case, func, select

from service.queue.models import JobStatus
from service.queue.tables import jobs, workers

ENDED = (JobStatus.SUCCEEDED.value, JobStatus.FAILED.value, JobStatus.CANCELLED.value)


@dataclass(frozen=True)
class Durations:
    """Training time of the ended jobs, as a cumulative histogram."""

    at_most: list[int]  # ended jobs with elapsed_seconds <= each bound, in the bounds' order
    count: int
    total_seconds: float


@dataclass(frozen=True)
class WorkerBeat:
    name: str
    heartbeat_at: datetime


@dataclass(frozen=True)
class QueueStats:
    jobs_by_status: dict[str, int]
    oldest_queued_at: datetime | None
    durations: Durations
    workers: list[WorkerBeat]


def read_stats(conn: Connection, *, duration_bounds: Sequence[float]) -> QueueStats:
    """Jobs by status, the oldest queued job's creation, the ended jobs' durations, the workers."""
    by_status = conn.execute(select(jobs.c.status, func.count()).group_by(jobs.c.status)).all()
    oldest = conn.execute(
        select(func.min(jobs.c.created_at)).where(jobs.c.status == JobStatus.QUEUED.value)
    ).scalar()
    durations = conn.execute(
        select(
            *(func.sum(case((jobs.c.elapsed_seconds <= bound, 1), else_=0)) for bound in duration_bounds),
            func.count(),
            func.coalesce(func.sum(jobs.c.elapsed_seconds), 0),
        ).where(jobs.c.status.in_(ENDED))
    ).one()
    beats = conn.execute(select(workers.c.name, workers.c.heartbeat_at)).all()
    return QueueStats(
        jobs_by_status={status: int(count) for status, count in by_status},
        oldest_queued_at=oldest,
        durations=Durations(
            at_most=[int(c or 0) for c in durations[: len(duration_bounds)]],
            count=int(durations[-2] or 0),
            total_seconds=float(durations[-1] or 0.0),
        ),
        workers=[WorkerBeat(name=name, heartbeat_at=beat) for name, beat in beats],
    )
