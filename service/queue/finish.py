"""Ending a job (succeeded, failed, cancelled) or handing it back (released), under its lease.

A job that ends gives its policy back in the same transaction (`policies.training_job_id`
cleared), so the policy takes rewards again and its final theta serves decisions at once.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import Connection, select, update

from service.db import utcnow
from service.jobs.models import JobStatus
from service.queue.lease import Lease, LeaseLost, owned, owned_update
from service.queue.tables import executions, jobs, policies
from service.queue.wake import notify


def _end_execution(conn: Connection, lease: Lease, outcome: str) -> None:
    conn.execute(
        update(executions).where(executions.c.id == lease.token).values(ended_at=utcnow(), outcome=outcome)
    )


def release_policy(conn: Connection, job_id: str, policy_id: str) -> None:
    conn.execute(
        update(policies)
        .where(policies.c.id == policy_id, policies.c.training_job_id == job_id)
        .values(training_job_id=None)
    )


def end(conn: Connection, lease: Lease, status: JobStatus, *, values: dict[str, Any] | None = None) -> None:
    """Set a final status, drop the lease and give the policy back."""
    now = utcnow()
    job_values = {
        "status": status.value,
        "lease_owner": None,
        "lease_expires_at": None,
        "finished_at": now,
        **(values or {}),
    }
    if conn.dialect.name == "postgresql":
        _end_in_one_statement(conn, lease, status, job_values, now)
        return
    row = owned_update(conn, lease, job_values)
    _end_execution(conn, lease, status.value)
    release_policy(conn, lease.job_id, row.policy_id)


def _end_in_one_statement(
    conn: Connection, lease: Lease, status: JobStatus, job_values: dict[str, Any], now: datetime
) -> None:
    """PostgreSQL: the three updates of `end` as data-modifying CTEs of one statement (one round
    trip). If the lease is gone the job's update matches no row: LeaseLost, and the transaction,
    with whatever the other two did, rolls back."""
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
    policy = (
        update(policies)
        .where(policies.c.id.in_(select(ended.c.policy_id)), policies.c.training_job_id == lease.job_id)
        .values(training_job_id=None)
        .returning(policies.c.id)
        .cte("released_policy")
    )
    if conn.execute(select(ended.c.policy_id).add_cte(execution).add_cte(policy)).first() is None:
        raise LeaseLost(f"job {lease.job_id} is no longer held by {lease.token}")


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
