"""An idle worker does not wait for its next poll: a new job wakes it.

The worker here polls only once an hour, so within the test's fail-safe deadline nothing but the
wake-up (NOTIFY on PostgreSQL, the database files changing on SQLite: service/queue/wake.py) can
explain it claiming a job. How soon a wake-up arrives is a figure for bench/, not a test.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from service.auth.caller import ANONYMOUS
from service.config import Settings
from service.db import make_engine, make_sessionmaker, transaction
from service.jobs import service
from service.jobs.schemas import JobCreate
from service.queue import wake
from service.queue import worker as worker_module
from service.queue.models import Job
from service.queue.worker import Worker
from service.tasks import WORKER_TASKS
from tests.waiting import wait_until

pytestmark = pytest.mark.slow  # a worker and training jobs

HOUR = 3600.0  # the poll interval: never reached within a test's fail-safe deadline


@dataclass
class Waits:
    """The worker's idle waits, as the test sees them: how many began, and whether one is under way."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    entered: int = 0
    waiting: bool = False

    def state(self) -> tuple[int, bool]:
        with self.lock:
            return self.entered, self.waiting


@pytest.fixture
def waits(monkeypatch: pytest.MonkeyPatch) -> Waits:
    """Every waiter the worker makes reports when its idle waits begin and end."""
    seen = Waits()
    real_make_waiter = worker_module.make_waiter

    def make_waiter(engine: Engine, stop: threading.Event) -> wake.Waiter:
        waiter = real_make_waiter(engine, stop)
        real_wait = waiter.wait

        def wait(timeout: float) -> None:
            with seen.lock:
                seen.entered += 1
                seen.waiting = True
            try:
                real_wait(timeout)
            finally:
                with seen.lock:
                    seen.waiting = False

        waiter.wait = wait  # type: ignore[method-assign]
        return waiter

    monkeypatch.setattr(worker_module, "make_waiter", make_waiter)
    return seen


@pytest.fixture
def idle_worker(settings: Settings, waits: Waits) -> Iterator[Worker]:
    """The real worker loop on a thread, polling hourly; no chores, and a heartbeat every 20 min
    (lease/3), so that on SQLite its own writes do not wake it either."""
    slow = settings.model_copy(update={"poll_interval": HOUR, "lease_seconds": HOUR})  # not validated
    worker = Worker(slow, WORKER_TASKS)
    failure: list[BaseException] = []

    def run() -> None:
        try:
            worker.run()
        except BaseException as exc:  # re-raised by the test
            failure.append(exc)

    thread = threading.Thread(target=run, name="test-worker", daemon=True)
    thread.start()
    try:
        yield worker
    finally:
        worker.stopping = True
        worker._wake.set()  # what SIGTERM does: ends a SQLite wait
        if settings.database_url.startswith("postgresql"):
            engine = make_engine(settings.database_url)
            with engine.begin() as conn:
                wake.notify(conn)  # ends a LISTEN wait, which does not watch the stop flag
            engine.dispose()
        thread.join(90)
        assert not thread.is_alive(), "the worker did not stop"
        assert not failure, failure


def test_idle_worker_claims_a_new_job_well_before_its_poll_interval(
    settings: Settings, idle_worker: Worker, waits: Waits, database_url: str
) -> None:
    engine = make_engine(database_url)
    factory = make_sessionmaker(engine)
    # Waits that must begin before the worker is idle with nothing to wake it: its first one; after a
    # job, on SQLite, the first wait ends at once (the job's own writes changed the files), the next holds.
    settle = 2 if database_url.startswith("sqlite") else 1
    needed = 1
    for i in range(3):

        def idle(needed: int = needed) -> tuple[int, bool] | None:
            entered, waiting = waits.state()
            return (entered, waiting) if entered >= needed and waiting else None

        entered, _ = wait_until(idle, f"the worker idle in its wait before job {i}")
        with transaction(factory) as s:
            body = JobCreate(environment="hello_world", epochs=1, seed=i)
            job_id = service.create_job(s, body, settings, caller=ANONYMOUS).id

        def succeeded(job_id: Any = job_id) -> Job | None:
            with Session(engine, expire_on_commit=False) as s, s.begin():
                job = s.scalars(select(Job).where(Job.id == job_id)).one()
            return job if job.status == "succeeded" else None

        # Long before the hourly poll: only the wake-up can have ended the wait the job arrived in.
        job = wait_until(succeeded, f"job {i} claimed and run by the waiting worker")
        assert job.started_at is not None and job.started_at >= job.created_at
        needed = entered + settle
    engine.dispose()
