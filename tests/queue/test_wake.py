"""An idle worker polls at most every 0.5 s, but a new job does not wait for its next poll."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from statistics import median

import pytest
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from service.auth.caller import ANONYMOUS
from service.config import Settings
from service.db import make_engine, make_sessionmaker, transaction
from service.jobs import service
from service.jobs.schemas import JobCreate
from service.queue.models import Job, WorkerRecord
from tests.conftest import WorkerProcess

pytestmark = pytest.mark.slow  # a worker process, and waits of its poll interval


def wait_until_idle(engine: Engine, worker: WorkerProcess, jobs_done: int, timeout: float = 30) -> None:
    """Wait for the worker's own heartbeat row to say: no job, `jobs_done` finished.

    A heartbeat is written every lease/3 (0.5 s here), independently of the claim loop, so once
    it reports the worker idle after its last job, the loop has gone on to claim, found nothing,
    and is waiting: a job created now lands somewhere in the middle of that wait.
    """
    name = f"{socket.gethostname()}:{worker.pid}"
    deadline = time.monotonic() + timeout
    while True:
        with Session(engine) as s, s.begin():
            row = s.get(WorkerRecord, name)
            state = (row.heartbeat_at > row.started_at, row.current_job_id, row.jobs_done) if row else None
        if state == (True, None, jobs_done):
            return
        assert time.monotonic() < deadline, f"worker {name} not idle after {jobs_done} jobs: {state}"
        time.sleep(0.05)


def test_idle_worker_claims_a_new_job_well_before_its_poll_interval(
    settings: Settings, start_worker: Callable[..., WorkerProcess], database_url: str
) -> None:
    engine = make_engine(database_url)
    factory = make_sessionmaker(engine)
    worker = start_worker(env={"PGS_POLL_INTERVAL": "0.5"})
    delays = []
    for i in range(5):
        wait_until_idle(engine, worker, jobs_done=i)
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
    engine.dispose()
    # a plain 0.5 s poll would give a median near 0.25 s
    assert median(delays) < 0.15, delays
