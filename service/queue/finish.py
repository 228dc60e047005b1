"""Ending a job (succeeded, failed, cancelled) or handing it back (released), under its lease.

A job that ends runs its task's `on_end` in the same transaction: training gives the job's policy
back there (`policies.training_job_id` cleared), so the policy takes rewards again and its final
theta serves decisions at once, or neither happens.
"""

from __future__ import annotations

from datetime import datetime, timedelta
from functools import cache
from typing import Any, Protocol

from sqlalchemy import Connection, Select, bindparam, select, update

from service.db import utcnow
from service.queue.lease import OWNED, Lease, LeaseLost, owned_params, owned_update
from service.queue.models import JobStatus
from service.queue.tables import executions, jobs
from service.queue.wake import notify


class OnEnd(Protocol):
    """What else changes when a job ends, written in the transaction that ends it (after the job's
    row, so only under a lease still held)."""

    def __call__(self, conn: Connection, job_id: str) -> None: ...


_END_EXECUTION = (
    update(executions)
    .where(executions.c.id == bindparam("token"))
    .values(ended_at=bindparam("ended_at", type_=executions.c.ended_at.type), outcome=bindparam("outcome"))
)


def _end_execution(conn: Connection, lease: Lease, outcome: str, now: datetime | None = None) -> None:
    conn.execute(_END_EXECUTION, {"token": lease.token, "ended_at": now or utcnow(), "outcome": outcome})


def end(
    conn: Connection,
    lease: Lease,
    status: JobStatus,
    *,
    on_end: OnEnd,
    values: dict[str, Any] | None = None,
) -> None:
    """Set a final status, drop the lease, end the execution, then `on_end`: one transaction."""
    now = utcnow()
    job_values = {
        "status": status.value,
        "lease_owner": None,
        "lease_expires_at": None,
        "finished_at": now,
        **(values or {}),
    }
    if conn.dialect.name == "postgresql":
        # One round trip: the job's and the execution's updates as data-modifying CTEs of one
        # statement. If the lease is gone the job's update matches no row: LeaseLost, and the
        # transaction, with whatever the execution's update did, rolls back.
        params = {
            **owned_params(lease, job_values),
            "token": lease.token,
            "ended_at": now,
            "outcome": status.value,
        }
        if conn.execute(_end_statement(tuple(sorted(job_values))), params).scalar() is None:
            raise LeaseLost(f"job {lease.job_id} is no longer held by {lease.token}")
    else:
        owned_update(conn, lease, job_values)
        _end_execution(conn, lease, status.value, now)
    on_end(conn, lease.job_id)


@cache
def _end_statement(columns: tuple[str, ...]) -> Select[Any]:
    ended = (
        update(jobs)
        .where(*OWNED)
        .values({c: bindparam(f"new_{c}", type_=jobs.c[c].type) for c in columns})
        .returning(jobs.c.id)
        .cte("ended_job")
    )
    execution = _END_EXECUTION.returning(executions.c.id).cte("ended_execution")
    return select(ended.c.id).add_cte(execution)


def release(conn: Connection, lease: Lease, *, values: dict[str, Any] | None = None) -> None:
    """Give the job back to the queue without spending an attempt (the worker is shutting down)."""
    owned_update(
        conn,
        lease,
        {
            "status": JobStatus.QUEUED.value,
            "lease_owner": None,
            "lease_expires_at": None,
            "attempts": lease.attempt - 1,  # the claim counted this attempt; the lease held it since
            "run_after": utcnow(),
            **(values or {}),
        },
    )
    _end_execution(conn, lease, "released")
    notify(conn)  # an idle worker may take it at once


def requeue(conn: Connection, lease: Lease, *, delay_seconds: float, error: str) -> None:
    """Queue the job for another attempt in `delay_seconds`, keeping the error to show meanwhile."""
    owned_update(
        conn,
        lease,
        {
            "status": JobStatus.QUEUED.value,
            "lease_owner": None,
            "lease_expires_at": None,
            "run_after": utcnow() + timedelta(seconds=delay_seconds),
            "error": error,
        },
    )
    _end_execution(conn, lease, "retry")
