"""Ending a job (succeeded, failed, cancelled) or handing it back (released), under its lease.

A job that ends runs its task's `on_end` in the same transaction: training gives the job's policy
back there (`policies.training_job_id` cleared), so the policy takes rewards again and its final
theta serves decisions at once, or neither happens.
"""

from __future__ import annotations

from datetime import datetime, timedelta
from functools import cache
from typing import Any, Protocol

from sqlalchemy import CTE, Connection, Select, bindparam, select, true, update

from service.db import utcnow
from service.queue import claim
from service.queue.claim import Claimed, NextClaim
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
    then_claim: NextClaim | None = None,
) -> Claimed | None:
    """Set a final status, drop the lease, end the execution, then `on_end`: one transaction. With
    `then_claim`, also claim that worker's next job in it (on PostgreSQL in the same statement as the
    job's end: one round trip fewer per job); the claimed job, or None."""
    now = utcnow()
    job_values = {
        "status": status.value,
        "lease_owner": None,
        "lease_expires_at": None,
        "finished_at": now,
        **(values or {}),
    }
    claimed = None
    if conn.dialect.name == "postgresql":
        # One round trip: the job's and the execution's updates (and the next claim) as data-modifying
        # CTEs of one statement. If the lease is gone the job's update matches no row: no row comes
        # back, LeaseLost, and the transaction, with whatever the other CTEs did, rolls back.
        params = {
            **owned_params(lease, job_values),
            "token": lease.token,
            "ended_at": now,
            "outcome": status.value,
        }
        columns = tuple(sorted(job_values))
        if then_claim is None:
            row = conn.execute(_end_statement(columns), params).first()
        else:
            params |= claim.params(then_claim.worker, then_claim.lease_seconds)
            row = conn.execute(_end_and_claim_statement(columns), params).first()
            if row is not None and row.id is not None:
                claimed = claim.received(conn, row, params)
        if row is None:
            raise LeaseLost(f"job {lease.job_id} is no longer held by {lease.token}")
    else:
        owned_update(conn, lease, job_values)
        _end_execution(conn, lease, status.value, now)
    on_end(conn, lease.job_id)
    if then_claim is not None and conn.dialect.name != "postgresql":
        claimed = claim.claim(conn, worker=then_claim.worker, lease_seconds=then_claim.lease_seconds)
    return claimed


def _ending(columns: tuple[str, ...]) -> tuple[CTE, CTE]:
    """The CTEs that end a job under its lease (writing `columns`) and its execution."""
    ended = (
        update(jobs)
        .where(*OWNED)
        .values({c: bindparam(f"new_{c}", type_=jobs.c[c].type) for c in columns})
        .returning(jobs.c.id)
        .cte("ended_job")
    )
    return ended, _END_EXECUTION.returning(executions.c.id).cte("ended_execution")


@cache
def _end_statement(columns: tuple[str, ...]) -> Select[Any]:
    ended, execution = _ending(columns)
    return select(ended.c.id).add_cte(execution)


@cache
def _end_and_claim_statement(columns: tuple[str, ...]) -> Select[Any]:
    """One row when the job ended under its lease: the claimed job's columns (NULL when nothing was
    claimable). The claim leaves out the job being ended: a row may be updated once per statement,
    and that job may look claimable to it (its lease expired, a late heartbeat) in the statement's
    snapshot, which does not see the end."""
    ended, execution = _ending(columns)
    claimed = claim.claiming(jobs.c.id != bindparam("lease_job_id")).cte("claimed")
    return (
        select(*claimed.c)
        .select_from(ended.outerjoin(claimed, true()))
        .add_cte(execution)
        .add_cte(claim.recording(claimed))
    )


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
