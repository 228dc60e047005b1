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
second statement of the transaction. Times are computed in Python and bound as parameters, so
the same SQL runs on both; the statements are built once.

A worker's next claim usually rides on the end of its last job: on PostgreSQL its CTEs join the
statement that ends the job (service/queue/finish.py), so a short job costs one round trip less.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from functools import cache
from typing import Any

from sqlalchemy import CTE, Connection, String, Update, bindparam, func, insert, select, update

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


@dataclass(frozen=True)
class NextClaim:
    """A claim asked of a statement that also does something else (finish.end: end a job and claim the
    worker's next one in one round trip)."""

    worker: str
    lease_seconds: float


# The claim's parameters are named `claim_*`, so that its CTEs can share a statement with a job's end.
_NOW = bindparam("claim_now", type_=UTCDateTime())
_EXPIRES = bindparam("claim_expires", type_=UTCDateTime())
_TOKEN = bindparam("claim_token", type_=String())
_WORKER = bindparam("claim_worker", type_=String())
_ORDER = (jobs.c.priority.desc(), jobs.c.created_at, jobs.c.id)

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


def claiming(*exclude: Any) -> Update:
    """The UPDATE that leases the best claimable job (not matching `exclude`), RETURNING the job."""

    def first(*where: Any) -> Any:
        return (
            select(jobs.c.id)
            .where(*where, *exclude)
            .order_by(*_ORDER)
            .limit(1)
            .with_for_update(skip_locked=True)  # rendered on PostgreSQL only
            .scalar_subquery()
        )

    queued = first(jobs.c.status == JobStatus.QUEUED.value, jobs.c.run_after <= _NOW)
    expired = first(jobs.c.status == JobStatus.RUNNING.value, jobs.c.lease_expires_at < _NOW)
    next_id = (
        select(jobs.c.id).where(jobs.c.id.in_([queued, expired])).order_by(*_ORDER).limit(1).scalar_subquery()
    )
    return (
        update(jobs)
        .where(jobs.c.id == next_id)
        .values(
            status=JobStatus.RUNNING.value,
            lease_owner=_TOKEN,
            lease_expires_at=_EXPIRES,
            attempts=jobs.c.attempts + 1,
            started_at=func.coalesce(jobs.c.started_at, _NOW),
        )
        .returning(*RETURNED)
    )


def recording(claimed: CTE) -> CTE:
    """PostgreSQL: the `job_executions` row of the `claimed` CTE's job, as a data-modifying CTE."""
    return (
        insert(executions)
        .from_select(
            ["id", "job_id", "worker", "attempt", "started_at", "lease_expires_at"],
            select(_TOKEN, claimed.c.id, _WORKER, claimed.c.attempts, _NOW, _EXPIRES),
        )
        .returning(executions.c.id)
        .cte("claimed_execution")
    )


_EXECUTION = executions.insert().values(
    id=_TOKEN,
    job_id=bindparam("claim_job_id"),
    worker=_WORKER,
    attempt=bindparam("claim_attempt"),
    started_at=_NOW,
    lease_expires_at=_EXPIRES,
)
"""SQLite: the execution's row, by a second statement of the claim's transaction."""


@cache
def _statement(dialect: str) -> Any:
    """The claim, built once per dialect: building these constructs cost more than running them (a
    profile of 500 empty jobs on PostgreSQL: 2.0 s of 4.0 s in claim(), most of it in SQLAlchemy's
    column collections). On PostgreSQL it records the execution too (one round trip)."""
    if dialect != "postgresql":
        return claiming()
    claimed = claiming().cte("claimed")
    return select(claimed).add_cte(recording(claimed))


def params(worker: str, lease_seconds: float) -> dict[str, Any]:
    """The claim's parameters: the time, the lease's end and its new token."""
    now = utcnow()
    return {
        "claim_now": now,
        "claim_expires": expiry(lease_seconds, now),
        "claim_token": f"{worker}/{uuid.uuid4().hex[:12]}",
        "claim_worker": worker,
    }


def received(conn: Connection, row: Any, params: dict[str, Any]) -> Claimed:
    """The claimed `row` as its worker receives it; on SQLite, its execution recorded first."""
    if conn.dialect.name != "postgresql":
        conn.execute(_EXECUTION, {**params, "claim_job_id": row.id, "claim_attempt": row.attempts})
    return Claimed(
        lease=Lease(
            job_id=row.id, token=params["claim_token"], worker=params["claim_worker"], attempt=row.attempts
        ),
        task=row.task,
        payload=row.payload,
        checkpoint=row.checkpoint,
        attempts=row.attempts,
        max_attempts=row.max_attempts,
        cancel_requested=bool(row.cancel_requested),
        error=row.error,
    )


def claim(conn: Connection, *, worker: str, lease_seconds: float) -> Claimed | None:
    """Lease the next job to `worker` and record the execution, or None when nothing is claimable."""
    values = params(worker, lease_seconds)
    row = conn.execute(_statement(conn.dialect.name), values).first()
    return None if row is None else received(conn, row, values)
