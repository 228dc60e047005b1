"""Four worker processes and 200 short jobs: each job runs once and succeeds, none is left queued."""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.auth.caller import ANONYMOUS
from service.config import Settings
from service.db import make_engine, make_sessionmaker, transaction
from service.jobs import service
from service.jobs.schemas import JobCreate
from service.queue.models import Job, JobExecution, WorkerRecord
from tests.conftest import WorkerProcess
from tests.waiting import wait_until

pytestmark = pytest.mark.slow  # 4 worker processes and 200 jobs

JOBS = 200


def test_4_workers_and_200_short_jobs_every_job_succeeds_exactly_once(
    settings: Settings, start_worker: Callable[..., WorkerProcess], database_url: str
) -> None:
    engine = make_engine(database_url)
    # A lease far longer than the test: a second claim of a job can then only be a wrong claim, not
    # the lease of a worker stalled on a loaded machine running out (a re-claim the queue allows,
    # and which tests/queue/test_recovery.py tests with short leases).
    for _ in range(4):
        start_worker(env={"PGS_LEASE_SECONDS": "120"})

    def registered() -> bool:
        with Session(engine) as s, s.begin():
            return s.scalar(select(func.count()).select_from(WorkerRecord)) == 4

    # All four in their loops before the jobs exist: none has the queue to itself while the others
    # are still starting (a process starts in seconds on a loaded machine; the jobs take less).
    wait_until(registered, "the 4 workers registered", interval=0.1)
    with transaction(make_sessionmaker(engine)) as s:
        for i in range(JOBS):
            service.create_job(
                s, JobCreate(environment="hello_world", epochs=2, seed=i), settings, caller=ANONYMOUS
            )
    deadline = time.monotonic() + 300
    while True:
        # one short transaction per look: on SQLite each one holds the write lock
        with Session(engine) as s, s.begin():
            succeeded = s.scalar(select(func.count()).select_from(Job).where(Job.status == "succeeded"))
        if succeeded == JOBS:
            break
        assert time.monotonic() < deadline, "the workers did not finish the jobs in 300 s"
        time.sleep(0.2)
    with Session(engine, expire_on_commit=False) as s, s.begin():
        statuses = Counter(s.scalars(select(Job.status)))
        executions = list(s.scalars(select(JobExecution)))
    engine.dispose()
    assert statuses == {"succeeded": JOBS}
    # each job was started once, and by one worker: never claimed while its lease was held
    assert Counter(e.job_id for e in executions) == dict.fromkeys({e.job_id for e in executions}, 1)
    assert len(executions) == JOBS and all(e.outcome == "succeeded" for e in executions)
    assert len({e.worker for e in executions}) > 1  # the work was shared
