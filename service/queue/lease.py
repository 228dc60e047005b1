"""Leases: a claimed job is a worker's for `lease_seconds`, renewed by its heartbeat and checkpoints.

A lease is named by a token unique to one claim. Every write of a worker carries it in its
WHERE clause, so once another worker has claimed the job again (the lease expired), the old
one's writes match no row: it raises `LeaseLost`, its transaction rolls back, and it stops.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta
from functools import cache
from typing import Any

from sqlalchemy import Connection, Update, bindparam, update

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


OWNED = (
    jobs.c.id == bindparam("lease_job_id"),
    jobs.c.lease_owner == bindparam("lease_token"),
    jobs.c.status == JobStatus.RUNNING.value,
)
"""The WHERE clause of every write under a lease: the job is still running, held by its token."""


def owned_params(lease: Lease, values: dict[str, Any] | None = None) -> dict[str, Any]:
    """The parameters of an `owned_statement`: the lease's, and the new values (named `new_<column>`,
    since a parameter named like a column would be SET in every table the statement updates)."""
    return {
        "lease_job_id": lease.job_id,
        "lease_token": lease.token,
        **{f"new_{c}": v for c, v in (values or {}).items()},
    }


@cache
def owned_statement(columns: tuple[str, ...]) -> Update:
    """UPDATE of `columns` of the job under its lease, built once per set of columns (building
    statements cost more than running them: service/queue/claim.py)."""
    return (
        update(jobs)
        .where(*OWNED)
        .values({c: bindparam(f"new_{c}", type_=jobs.c[c].type) for c in columns})
        .returning(jobs.c.cancel_requested)
    )


def owned_update(conn: Connection, lease: Lease, values: dict[str, Any]) -> Any:
    """UPDATE the job only while `lease` holds it; the row (cancel_requested) or LeaseLost."""
    row = conn.execute(owned_statement(tuple(sorted(values))), owned_params(lease, values)).first()
    if row is None:
        raise LeaseLost(f"job {lease.job_id} is no longer held by {lease.token}")
    return row


_RENEW_EXECUTION = (
    update(executions)
    .where(executions.c.id == bindparam("token"))
    .values(lease_expires_at=bindparam("expires", type_=executions.c.lease_expires_at.type))
)


def renew(conn: Connection, lease: Lease, seconds: float, values: dict[str, Any] | None = None) -> bool:
    """Extend the lease (and write `values` with it); True when a client asked to cancel the job."""
    expires = expiry(seconds)
    row = owned_update(conn, lease, {"lease_expires_at": expires, **(values or {})})
    conn.execute(_RENEW_EXECUTION, {"token": lease.token, "expires": expires})
    return bool(row.cancel_requested)
