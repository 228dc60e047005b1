"""Claiming: one statement takes the best claimable job and leases it.

Claimable: queued and due (`run_after` passed), or running with an expired lease (its
worker died or stalled). Best: highest priority, then oldest.

The two kinds are looked up by two sub-SELECTs, each the first row of one range of the index
`ix_jobs_claim` (status, priority DESC, created_at, id): `status = 'queued'` walked in claim
order until a due job, `status = 'running'` (one row per busy worker) until an expired lease.
A single `status = A OR status = B` condition cannot be read in that order from the index,
so it scanned and sorted the table on every claim. The better of the two candidates (at
most two rows, by primary key) is the one updated: still ONE statement per claim, with the
same choice as the `OR`.

On PostgreSQL each sub-SELECT is `FOR UPDATE SKIP LOCKED`, so concurrent claims take
different rows without waiting (the losing candidate stays locked only until this claim
commits, and is skipped meanwhile); on SQLite the statement runs in a `BEGIN IMMEDIATE`
transaction (service/db.py), which already makes it the only writer. On PostgreSQL the
`job_executions` row is inserted by a CTE of the same statement (one round trip); on SQLite by a
second statement of the transaction. Times are computed
in Python and bound as parameters, so the same SQL runs on both; the statements are built once.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from functools import cache
from typing import Any

from sqlalchemy import Connection, String, bindparam, func, insert, select, update

from service.db import UTCDateTime, utcnow
from service.queue.lease import Lease, expiry
from service.queue.models import JobStatus
from service.queue.tables import executions, jobs


@dataclass(frozen=True)
class Claimed:
    """A job as its worker receives it."""

    lease: Lease
    task: str
    payload: dict[str, Any]
    checkpoint: dict[str, Any] | None
    attempts: int
    max_attempts: int
    cancel_requested: bool
    error: str | None


@cache
def _statements(dialect: str) -> tuple[Any, Any | None]:
    """The claim (and, on SQLite, the execution's insert), built once per dialect with bound
    parameters: building these constructs cost more than running them (a profile of 500 empty
    jobs on PostgreSQL: 2.0 s of 4.0 s in claim(), most of it in SQLAlchemy's column collections)."""
    now = bindparam("now", type_=UTCDateTime())
    expires = bindparam("expires", type_=UTCDateTime())
    token = bindparam("token", type_=String())
    order = (jobs.c.priority.desc(), jobs.c.created_at, jobs.c.id)

    def first(*where: Any) -> Any:
        return (
            select(jobs.c.id)
            .where(*where)
            .order_by(*order)
            .limit(1)
            .with_for_update(skip_locked=True)  # rendered on PostgreSQL only
            .scalar_subquery()
        )

    queued = first(jobs.c.status == JobStatus.QUEUED.value, jobs.c.run_after <= now)
    expired = first(jobs.c.status == JobStatus.RUNNING.value, jobs.c.lease_expires_at < now)
    next_id = (
        select(jobs.c.id).where(jobs.c.id.in_([queued, expired])).order_by(*order).limit(1).scalar_subquery()
    )
    claiming = (
        update(jobs)
        .where(jobs.c.id == next_id)
        .values(
            status=JobStatus.RUNNING.value,
            lease_owner=token,
            lease_expires_at=expires,
            attempts=jobs.c.attempts + 1,
            started_at=func.coalesce(jobs.c.started_at, now),
        )
        .returning(*RETURNED)
    )
    if dialect != "postgresql":
        execution = executions.insert().values(
            id=token,
            job_id=bindparam("job_id"),
            worker=bindparam("worker"),
            attempt=bindparam("attempt"),
            started_at=now,
            lease_expires_at=expires,
        )
        return claiming, execution
    # One round trip: the execution row is inserted by a data-modifying CTE of the claim.
    claimed = claiming.cte("claimed")
    execution_cte = (
        insert(executions)
        .from_select(
            ["id", "job_id", "worker", "attempt", "started_at", "lease_expires_at"],
            select(
                token, claimed.c.id, bindparam("worker", type_=String()), claimed.c.attempts, now, expires
            ),
        )
        .returning(executions.c.id)
        .cte("execution")
    )
    return select(claimed).add_cte(execution_cte), None


RETURNED = (
    jobs.c.id,
    jobs.c.task,
    jobs.c.payload,
    jobs.c.checkpoint,
    jobs.c.attempts,
    jobs.c.max_attempts,
    jobs.c.cancel_requested,
    jobs.c.error,
)


def claim(conn: Connection, *, worker: str, lease_seconds: float) -> Claimed | None:
    """Lease the next job to `worker` and record the execution, or None when nothing is claimable."""
    now = utcnow()
    token = f"{worker}/{uuid.uuid4().hex[:12]}"
    expires = expiry(lease_seconds, now)
    claiming, execution = _statements(conn.dialect.name)
    params = {"now": now, "expires": expires, "token": token, "worker": worker}
    row = conn.execute(claiming, params).first()
    if row is None:
        return None
    if execution is not None:
        conn.execute(execution, {**params, "job_id": row.id, "attempt": row.attempts})
    return Claimed(
        lease=Lease(job_id=row.id, token=token, worker=worker, attempt=row.attempts),
        task=row.task,
        payload=row.payload,
        checkpoint=row.checkpoint,
        attempts=row.attempts,
        max_attempts=row.max_attempts,
        cancel_requested=bool(row.cancel_requested),
        error=row.error,
    )
