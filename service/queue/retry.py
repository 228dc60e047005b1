"""The retry policy: exponential backoff up to the job's `max_attempts`, then failure."""

from __future__ import annotations

from sqlalchemy import Connection

from service.queue import finish
from service.queue.finish import OnEnd
from service.queue.lease import Lease
from service.queue.models import JobStatus


def backoff_seconds(attempt: int, *, base: float, cap: float) -> float:
    """base * 2^(attempt - 1), at most `cap`: 1 s, 2 s, 4 s ... with the defaults."""
    return float(min(cap, base * 2 ** max(0, attempt - 1)))


def retry_or_fail(
    conn: Connection,
    lease: Lease,
    *,
    max_attempts: int,
    error: str,
    base: float,
    cap: float,
    on_end: OnEnd,
) -> JobStatus:
    """After a failed attempt: queue the job again with a delay, or end it as failed if that was the last."""
    if lease.attempt >= max_attempts:
        message = f"failed on attempt {lease.attempt} of {max_attempts}: {error}"
        finish.end(conn, lease, JobStatus.FAILED, on_end=on_end, values={"error": message})
        return JobStatus.FAILED
    delay = backoff_seconds(lease.attempt, base=base, cap=cap)
    finish.requeue(
        conn,
        lease,
        delay_seconds=delay,
        error=f"attempt {lease.attempt} of {max_attempts} failed (retrying in {delay:g} s): {error}",
    )
    return JobStatus.QUEUED
