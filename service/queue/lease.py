"""Leases: a claimed job is a worker's for `lease_seconds`, renewed by its heartbeat and checkpoints.

A lease is named by a token unique to one claim. Every write of a worker carries it in its
WHERE clause, so once another worker has claimed the job again (the lease expired), the old
one's writes match no row: it raises `LeaseLost`, its transaction rolls back, and it stops.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import Connection, update

from service.db import utcnow
from service.queue.models import JobStatus
from service.queue.tables import executions, jobs


class LeaseLost(Exception):
    """The job is no longer this worker's: its lease expired and it was claimed again, or it ended."""


@dataclass(frozen=True)
class Lease:
    job_id: str
    token: str
    worker: str
    attempt: int


def expiry(seconds: float, now: datetime | None = None) -> datetime:
    return (now or utcnow()) + timedelta(seconds=seconds)


def owned(lease: Lease) -> tuple[Any, ...]:
    """The WHERE clause of every write under `lease`: the job is still running, held by its token."""
    return (
        jobs.c.id == lease.job_id,
        jobs.c.lease_owner == lease.token,
        jobs.c.status == JobStatus.RUNNING.value,
    )


def owned_update(conn: Connection, lease: Lease, values: dict[str, Any]) -> Any:
    """UPDATE the job only while `lease` holds it; the row (policy_id, cancel_requested) or LeaseLost."""
    row = conn.execute(
        update(jobs)
        .where(*owned(lease))
        .values(**values)
        .returning(jobs.c.policy_id, jobs.c.cancel_requested)
    ).first()
    if row is None:
        raise LeaseLost(f"job {lease.job_id} is no longer held by {lease.token}")
    return row


def renew(conn: Connection, lease: Lease, seconds: float, values: dict[str, Any] | None = None) -> bool:
    """Extend the lease (and write `values` with it); True when a client asked to cancel the job."""
    expires = expiry(seconds)
    row = owned_update(conn, lease, {"lease_expires_at": expires, **(values or {})})
    conn.execute(update(executions).where(executions.c.id == lease.token).values(lease_expires_at=expires))
    return bool(row.cancel_requested)
