"""An idle worker polls at most every 0.5 s, but a new job does not wait for its next poll."""

from __future__ import annotations

import time
from collections.abc import Callable
from statistics import median

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.auth.caller import ANONYMOUS
from service.config import Settings
from service.db import make_engine, make_sessionmaker, transaction
from service.jobs import service
from service.jobs.schemas import JobCreate
from service.queue.models import Job
from tests.conftest import WorkerProcess


def test_idle_worker_claims_a_new_job_well_before_its_poll_interval(
    settings: Settings, start_worker: Callable[..., WorkerProcess], database_url: str
) -> None:
    engine = make_engine(database_url)
    factory = make_sessionmaker(engine)
    start_worker(env={"PGS_POLL_INTERVAL": "0.5"})
    time.sleep(2.0)  # the worker is up, found nothing, and is idle
    delays = []
    for i in range(5):
        with transaction(factory) as s:
            body = JobCreate(environment="hello_world", epochs=1, seed=i)
            job_id = service.create_job(s, body, settings, caller=ANONYMOUS).id
        deadline = time.monotonic() + 10
        while True:
            with Session(engine, expire_on_commit=False) as s, s.begin():
                job = s.scalars(select(Job).where(Job.id == job_id)).one()
            if job.status == "succeeded":
                break
            assert time.monotonic() < deadline, job.status
            time.sleep(0.05)
        assert job.started_at is not None
        delays.append((job.started_at - job.created_at).total_seconds())
        time.sleep(0.3)  # idle again, mid-poll
    engine.dispose()
    # a plain 0.5 s poll would give a median near 0.25 s
    assert median(delays) < 0.15, delays
