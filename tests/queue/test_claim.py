"""The claim's choice: due queued jobs and expired leases, by priority then age, in one statement."""

from __future__ import annotations

from datetime import timedelta

from sqlalchemy import update

from service.config import Settings
from service.db import make_engine, make_sessionmaker, transaction, utcnow
from service.jobs import service
from service.jobs.schemas import JobCreate
from service.queue.claim import claim
from service.queue.tables import jobs


def test_claim_order_across_queued_and_expired_jobs(settings: Settings, database_url: str) -> None:
    engine = make_engine(database_url)
    ids = []
    with transaction(make_sessionmaker(engine)) as s:
        for i, priority in enumerate([0, 0, 5, 9, 9, 1]):
            body = JobCreate(environment="hello_world", epochs=1, seed=i, priority=priority)
            ids.append(service.create_job(s, body, settings).id)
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
