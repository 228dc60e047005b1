"""The claim's choice (due queued jobs and expired leases, by priority then age) and writes under a lease."""

from __future__ import annotations

from datetime import timedelta

import pytest
from sqlalchemy import Engine, select, update

from service.auth.caller import ANONYMOUS
from service.config import Settings
from service.db import make_engine, make_sessionmaker, transaction, utcnow
from service.jobs import service
from service.jobs.repository import release_policy
from service.jobs.schemas import JobCreate
from service.policies.interface import policies
from service.queue import finish
from service.queue.claim import NextClaim, claim
from service.queue.lease import LeaseLost
from service.queue.models import JobStatus
from service.queue.tables import executions, jobs


def test_claim_order_across_queued_and_expired_jobs(settings: Settings, database_url: str) -> None:
    engine = make_engine(database_url)
    ids = []
    with transaction(make_sessionmaker(engine)) as s:
        for i, priority in enumerate([0, 0, 5, 9, 9, 1]):
            body = JobCreate(environment="hello_world", epochs=1, seed=i, priority=priority)
            ids.append(service.create_job(s, body, settings, caller=ANONYMOUS).id)
    now = utcnow()
    with engine.begin() as conn:
        # 9 (newer): not due yet; 5: running with an expired lease; 1: running, lease held
        conn.execute(update(jobs).where(jobs.c.id == ids[4]).values(run_after=now + timedelta(hours=1)))
        conn.execute(
            update(jobs)
            .where(jobs.c.id == ids[2])
            .values(status="running", lease_owner="dead", lease_expires_at=now - timedelta(seconds=1))
        )
        conn.execute(
            update(jobs)
            .where(jobs.c.id == ids[5])
            .values(status="running", lease_owner="alive", lease_expires_at=now + timedelta(hours=1))
        )
    order = []
    while True:
        with engine.begin() as conn:
            claimed = claim(conn, worker="test", lease_seconds=60)
        if claimed is None:
            break
        order.append(claimed.lease.job_id)
    engine.dispose()
    assert order == [ids[3], ids[2], ids[0], ids[1]]


def test_ending_under_a_lost_lease_changes_nothing(settings: Settings, database_url: str) -> None:
    engine = make_engine(database_url)
    with transaction(make_sessionmaker(engine)) as s:
        created = service.create_job(
            s, JobCreate(environment="hello_world", epochs=1, seed=1), settings, caller=ANONYMOUS
        )
        job_id, policy_id = created.id, created.policy_id
    with engine.begin() as conn:
        first = claim(conn, worker="a", lease_seconds=60)
        assert first is not None
        conn.execute(update(jobs).where(jobs.c.id == job_id).values(lease_expires_at=utcnow() - timedelta(1)))
    with engine.begin() as conn:
        second = claim(conn, worker="b", lease_seconds=60)
    assert second is not None and second.lease.job_id == job_id and second.attempts == 2
    with pytest.raises(LeaseLost), engine.begin() as conn:
        finish.end(conn, first.lease, JobStatus.SUCCEEDED, on_end=release_policy)
    with engine.connect() as conn:
        job = conn.execute(select(jobs).where(jobs.c.id == job_id)).one()
        outcomes = {r.id: r.outcome for r in conn.execute(select(executions.c.id, executions.c.outcome))}
        locked = conn.scalar(select(policies.c.training_job_id).where(policies.c.id == policy_id))
    assert job.status == "running" and job.lease_owner == second.lease.token
    assert outcomes == {first.lease.token: None, second.lease.token: None} and locked == job_id
    with engine.begin() as conn:
        finish.end(conn, second.lease, JobStatus.SUCCEEDED, on_end=release_policy)
    with engine.connect() as conn:
        job = conn.execute(select(jobs).where(jobs.c.id == job_id)).one()
        outcome = conn.scalar(select(executions.c.outcome).where(executions.c.id == second.lease.token))
        locked = conn.scalar(select(policies.c.training_job_id).where(policies.c.id == policy_id))
    engine.dispose()
    assert job.status == "succeeded" and job.lease_owner is None and job.finished_at is not None
    assert outcome == "succeeded" and locked is None


def _training_jobs(engine: Engine, settings: Settings, count: int) -> list[str]:
    with transaction(make_sessionmaker(engine)) as s:
        return [
            service.create_job(
                s, JobCreate(environment="hello_world", epochs=1, seed=i), settings, caller=ANONYMOUS
            ).id
            for i in range(count)
        ]


def test_a_jobs_end_claims_the_next_in_its_transaction(settings: Settings, database_url: str) -> None:
    """`then_claim`: the end and the next claim (with its execution) commit together; the job being
    ended is never its own next, even with its lease expired (a late heartbeat)."""
    engine = make_engine(database_url)
    first_id, second_id = _training_jobs(engine, settings, 2)
    with engine.begin() as conn:
        first = claim(conn, worker="w", lease_seconds=60)
        assert first is not None and first.lease.job_id == first_id
        conn.execute(
            update(jobs).where(jobs.c.id == first_id).values(lease_expires_at=utcnow() - timedelta(1))
        )
    with engine.begin() as conn:
        second = finish.end(
            conn, first.lease, JobStatus.SUCCEEDED, on_end=release_policy, then_claim=NextClaim("w", 60)
        )
    assert second is not None and second.lease.job_id == second_id and second.attempts == 1
    assert second.task == "training" and second.checkpoint is None and not second.cancel_requested
    with engine.begin() as conn:
        last = finish.end(
            conn, second.lease, JobStatus.SUCCEEDED, on_end=release_policy, then_claim=NextClaim("w", 60)
        )
    assert last is None  # nothing left to claim
    with engine.connect() as conn:
        rows = {r.id: r for r in conn.execute(select(jobs))}
        outcomes = {
            r.job_id: (r.id, r.worker, r.attempt, r.outcome)
            for r in conn.execute(select(executions).order_by(executions.c.started_at))
        }
        locked = conn.scalars(select(policies.c.training_job_id)).all()
    engine.dispose()
    assert rows[first_id].status == rows[second_id].status == "succeeded"
    assert rows[second_id].started_at is not None and rows[second_id].lease_owner is None
    assert outcomes == {
        first_id: (first.lease.token, "w", 1, "succeeded"),
        second_id: (second.lease.token, "w", 1, "succeeded"),
    }
    assert locked == [None, None]


def test_an_end_under_a_lost_lease_claims_nothing(settings: Settings, database_url: str) -> None:
    engine = make_engine(database_url)
    first_id, second_id = _training_jobs(engine, settings, 2)
    with engine.begin() as conn:
        first = claim(conn, worker="a", lease_seconds=60)
        assert first is not None and first.lease.job_id == first_id
        conn.execute(
            update(jobs).where(jobs.c.id == first_id).values(lease_expires_at=utcnow() - timedelta(1))
        )
    with engine.begin() as conn:
        again = claim(conn, worker="b", lease_seconds=60)
        assert again is not None and again.lease.job_id == first_id
    with pytest.raises(LeaseLost), engine.begin() as conn:
        finish.end(
            conn, first.lease, JobStatus.SUCCEEDED, on_end=release_policy, then_claim=NextClaim("a", 60)
        )
    with engine.connect() as conn:
        rows = {r.id: r for r in conn.execute(select(jobs))}
        claims = conn.scalars(select(executions.c.job_id)).all()
    engine.dispose()
    assert rows[second_id].status == "queued" and rows[second_id].attempts == 0
    assert rows[first_id].lease_owner == again.lease.token and sorted(claims) == [first_id, first_id]


def test_a_caught_lease_lost_leaves_the_lost_job_as_it_was(settings: Settings, database_url: str) -> None:
    """Even a caller that catches LeaseLost and commits has written nothing for the job it lost:
    not its row, not its execution, not its task's on_end (the policy stays the job's)."""
    engine = make_engine(database_url)
    (job_id,) = _training_jobs(engine, settings, 1)
    with engine.begin() as conn:
        first = claim(conn, worker="a", lease_seconds=60)
        assert first is not None
        conn.execute(update(jobs).where(jobs.c.id == job_id).values(lease_expires_at=utcnow() - timedelta(1)))
    with engine.begin() as conn:
        again = claim(conn, worker="b", lease_seconds=60)
        assert again is not None and again.lease.job_id == job_id
    with engine.begin() as conn, pytest.raises(LeaseLost):
        finish.end(conn, first.lease, JobStatus.SUCCEEDED, on_end=release_policy)
    with engine.connect() as conn:
        job = conn.execute(select(jobs).where(jobs.c.id == job_id)).one()
        ended = conn.execute(select(executions.c.ended_at, executions.c.outcome)).all()
        locked = conn.scalars(select(policies.c.training_job_id)).all()
    engine.dispose()
    assert job.status == "running" and job.lease_owner == again.lease.token
    assert ended == [(None, None), (None, None)] and locked == [job_id]
