"""The claim's choice (due queued jobs and expired leases, by priority then age) and writes under a lease."""

from __future__ import annotations

from datetime import timedelta

import pytest
from sqlalchemy import select, update

from service.auth.caller import ANONYMOUS
from service.config import Settings
from service.db import make_engine, make_sessionmaker, transaction, utcnow
from service.jobs import service
from service.jobs.repository import release_policy
from service.jobs.schemas import JobCreate
from service.policies.interface import policies
from service.queue import finish
from service.queue.claim import claim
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
