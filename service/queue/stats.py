"""The queue's figures for /metrics, read with a handful of aggregate queries at each scrape."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import Connection, func, select

from service.queue.models import JobStatus
from service.queue.tables import jobs, workers


@dataclass(frozen=True)
class WorkerBeat:
    name: str
    heartbeat_at: datetime


@dataclass(frozen=True)
class QueueStats:
    jobs_by_status: dict[str, int]
    oldest_queued_at: datetime | None
    workers: list[WorkerBeat]


def read_stats(conn: Connection) -> QueueStats:
    """Jobs by status, the oldest queued job's creation, the workers."""
    by_status = conn.execute(select(jobs.c.status, func.count()).group_by(jobs.c.status)).all()
    oldest = conn.execute(
        select(func.min(jobs.c.created_at)).where(jobs.c.status == JobStatus.QUEUED.value)
    ).scalar()
    beats = conn.execute(select(workers.c.name, workers.c.heartbeat_at)).all()
    return QueueStats(
        jobs_by_status={status: int(count) for status, count in by_status},
        oldest_queued_at=oldest,
        workers=[WorkerBeat(name=name, heartbeat_at=beat) for name, beat in beats],
    )
