"""Ending a job (succeeded, failed, cancelled) or handing it back (released), under its lease.

A job that ends runs its task's `on_end` in the same transaction: training gives the job's policy
back there (`policies.training_job_id` cleared), so the policy takes rewards again and its final
theta serves decisions at once, or neither happens.

On PostgreSQL a job's end is one statement: the job's and its execution's updates, the worker's next
claim, and an `on_end` declared as one statement (`ends_with`), as data-modifying CTEs. With the
transaction's BEGIN and COMMIT, an empty training job costs three round trips.
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import datetime, timedelta
from functools import cache
from typing import Any, Protocol

from sqlalchemy import Connection, Select, Update, bindparam, select, true, update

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


_STATEMENT_OF: dict[OnEnd, Update] = {}


def ends_with(statement: Update) -> Callable[[OnEnd], OnEnd]:
    """Declares that the decorated `on_end` runs only `statement` (an UPDATE of the feature's own
    tables, never the queue's), with the ended job's id as its `:job` parameter. On PostgreSQL the
    queue then runs it inside the statement that ends the job (a CTE that writes only if the job's
    row was ended under its lease): one round trip fewer per job. The function itself, unchanged, is
    what SQLite and every other caller run."""

    def declare(on_end: OnEnd) -> OnEnd:
        _STATEMENT_OF[on_end] = statement
        return on_end

    return declare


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
        # One round trip: the job's and the execution's updates (the next claim, the on_end) as
        # data-modifying CTEs of one statement. If the lease is gone the job's update matches no
        # row: no row comes back, LeaseLost, and the transaction, with the claim, rolls back.
        params = {
            **owned_params(lease, job_values),
            "token": lease.token,
            "ended_at": now,
            "outcome": status.value,
        }
        then = _STATEMENT_OF.get(on_end)
        if then is not None:
            params["job"] = lease.job_id
        if then_claim is not None:
            params |= claim.params(then_claim.worker, then_claim.lease_seconds)
        statement = _end_statement(tuple(sorted(job_values)), then, then_claim is not None)
        row = conn.execute(statement, params).first()
        if row is None:
            raise LeaseLost(f"job {lease.job_id} is no longer held by {lease.token}")
        if then_claim is not None and row.id is not None:
            claimed = claim.received(conn, row, params)
        if then is None:
            on_end(conn, lease.job_id)
        return claimed
    owned_update(conn, lease, job_values)
    _end_execution(conn, lease, status.value, now)
    on_end(conn, lease.job_id)
    if then_claim is not None:
        claimed = claim.claim(conn, worker=then_claim.worker, lease_seconds=then_claim.lease_seconds)
    return claimed


@cache
def _end_statement(columns: tuple[str, ...], then: Update | None, claims: bool) -> Select[Any]:
    """The job's end (writing `columns`) and its execution's, then `then` (the on_end, if declared
    as one statement) and, if `claims`, the worker's next claim. One row when the job ended under
    its lease: with a claim, the claimed job's columns (NULL when nothing was claimable). The claim
    leaves out the job being ended: a row may be updated once per statement, and that job may look
    claimable to it (its lease expired, a late heartbeat) in the statement's snapshot, which does
    not see the end."""
    ended = (
        update(jobs)
        .where(*OWNED)
        .values({c: bindparam(f"new_{c}", type_=jobs.c[c].type) for c in columns})
        .returning(jobs.c.id)
        .cte("ended_job")
    )
    # The others write only if the job was ended under its lease (else the caller gets LeaseLost),
    # so that even a caller that went on and committed has written nothing for the lost job.
    ended_here = select(ended.c.id).exists()
    ctes = [_END_EXECUTION.where(ended_here).returning(executions.c.id).cte("ended_execution")]
    if then is not None:
        ctes.append(then.where(ended_here).cte("on_end"))
    if not claims:
        return select(ended.c.id).add_cte(*ctes)
    claimed = claim.claiming(jobs.c.id != bindparam("lease_job_id")).cte("claimed")
    return (
        select(*claimed.c)
        .select_from(ended.outerjoin(claimed, true()))
        .add_cte(*ctes, claim.recording(claimed))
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
