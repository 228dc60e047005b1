"""Ending a job (succeeded, failed, cancelled) or handing it back (released), under its lease.

A job that ends runs the `on_end` of the package that queued it in the same transaction: the
jobs package gives the job's policy back there (`policies.training_job_id` cleared), so the
policy takes rewards again and its final theta serves decisions at once, or neither happens.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Protocol

from sqlalchemy import Connection, select, update

from service.db import utcnow
from service.queue.lease import Lease, LeaseLost, owned, owned_update
from service.queue.models import JobStatus
from service.queue.tables import executions, jobs
from service.queue.wake import notify


class OnEnd(Protocol):
    """What else changes when a job ends, written in the transaction that ends it (after the job's
    row, so only under a lease still held)."""

    def __call__(self, conn: Connection, job_id: str, policy_id: str) -> None: ...


def _end_execution(conn: Connection, lease: Lease, outcome: str) -> None:
    conn.execute(
        update(executions).where(executions.c.id == lease.token).values(ended_at=utcnow(), outcome=outcome)
    )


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
        policy_id = _end_in_one_statement(conn, lease, status, job_values, now)
    else:
        policy_id = owned_update(conn, lease, job_values).policy_id
        _end_execution(conn, lease, status.value)
    on_end(conn, lease.job_id, policy_id)


def _end_in_one_statement(
    conn: Connection, lease: Lease, status: JobStatus, job_values: dict[str, Any], now: datetime
) -> str:
    """PostgreSQL: the job's and the execution's updates as data-modifying CTEs of one statement
    (one round trip); the job's policy id. If the lease is gone the job's update matches no row:
    LeaseLost, and the transaction, with whatever the execution's update did, rolls back."""
    ended = (
        update(jobs).where(*owned(lease)).values(**job_values).returning(jobs.c.policy_id).cte("ended_job")
    )
    execution = (
        update(executions)
        .where(executions.c.id == lease.token)
        .values(ended_at=now, outcome=status.value)
        .returning(executions.c.id)
        .cte("ended_execution")
    )
    policy_id = conn.execute(select(ended.c.policy_id).add_cte(execution)).scalar()
    if policy_id is None:
        raise LeaseLost(f"job {lease.job_id} is no longer held by {lease.token}")
    return str(policy_id)


def release(conn: Connection, lease: Lease, *, values: dict[str, Any] | None = None) -> None:
    """Give the job back to the queue without spending an attempt (the worker is shutting down)."""
    owned_update(
        conn,
        lease,
        {
            "status": JobStatus.QUEUED.value,
            "lease_owner": None,
            "lease_expires_at": None,
            "attempts": jobs.c.attempts - 1,
            "run_after": utcnow(),
            **(values or {}),
        },
    )
    _end_execution(conn, lease, "released")
    notify(conn)  # an idle worker may take it at once


def requeue(conn: Connection, lease: Lease, *, run_after: Any, error: str) -> None:
    """Queue the job for another attempt after `run_after`, keeping the error to show meanwhile."""
    owned_update(
        conn,
        lease,
        {
            "status": JobStatus.QUEUED.value,
            "lease_owner": None,
            "lease_expires_at": None,
            "run_after": run_after,
            "error": error,
        },
    )
    _end_execution(conn, lease, "retry")
