"""The queue on its own, with tasks that name no domain: no policy, no training, only a task name and
a JSON payload. Two claimers never get one job twice; a job whose worker died is resumed from its
checkpoint after the lease; a failing task is retried up to its attempts; cancel; an unknown task."""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Iterator
from datetime import timedelta
from typing import Any

import pytest
from sqlalchemy import Connection, Engine, select, update
from sqlalchemy.orm import Session, sessionmaker

from service.config import Settings
from service.db import make_engine, make_sessionmaker, transaction, utcnow
from service.queue import finish
from service.queue.claim import claim
from service.queue.defer import AlreadyEnded, cancel, defer
from service.queue.lease import renew
from service.queue.models import Job, JobExecution, JobStatus
from service.queue.tables import jobs
from service.queue.worker import Execution, Task, Worker

ENDED: list[str] = []  # the jobs whose task's on_end ran, in order


def _record_end(conn: Connection, job_id: str) -> None:
    ENDED.append(job_id)


def _echo(execution: Execution) -> None:
    """Succeeds with its payload and the checkpoint it started from as its result."""
    result = {"payload": execution.claimed.payload, "resumed_from": execution.claimed.checkpoint}
    with execution.final_transaction() as conn:
        execution.end(conn, JobStatus.SUCCEEDED, values={"result": result})


def _fails_twice(execution: Execution) -> None:
    if execution.lease.attempt <= 2:
        raise RuntimeError(f"flaky on attempt {execution.lease.attempt}")
    _echo(execution)


ECHO = Task(run=_echo, on_end=_record_end)
FLAKY = Task(run=_fails_twice, on_end=_record_end)


@pytest.fixture
def engine(database_url: str) -> Iterator[Engine]:
    ENDED.clear()
    engine = make_engine(database_url)
    yield engine
    engine.dispose()


@pytest.fixture
def sessions(engine: Engine) -> sessionmaker[Session]:
    return make_sessionmaker(engine)


def _defer(sessions: sessionmaker[Session], task: str, n: int = 1, **options: Any) -> list[str]:
    with transaction(sessions) as session:
        return [defer(session, task=task, payload={"n": i}, **options).id for i in range(n)]


def _job(sessions: sessionmaker[Session], job_id: str) -> tuple[Job, list[JobExecution]]:
    with sessions() as session:
        job = session.get(Job, job_id)
        assert job is not None
        runs = session.scalars(
            select(JobExecution).where(JobExecution.job_id == job_id).order_by(JobExecution.attempt)
        )
        return job, list(runs)


def _work(database_url: str, tasks: dict[str, Task], **settings: Any) -> int:
    """A real worker in burst mode, in a thread of its own (no signal handlers in the test)."""
    worker = Worker(Settings(database_url=database_url, **settings), tasks, name="generic-worker")
    done: list[int] = []
    thread = threading.Thread(target=lambda: done.append(worker.run(burst=True)))
    thread.start()
    thread.join()
    return done[0]


def test_two_claimers_racing_never_get_one_job_twice_and_get_every_job(
    engine: Engine, sessions: sessionmaker[Session]
) -> None:
    ids = _defer(sessions, "echo", 60)
    claimed: dict[str, list[str]] = {"a": [], "b": []}
    start = threading.Barrier(2)
    errors: list[BaseException] = []

    def claimer(name: str) -> None:
        try:
            start.wait()
            while True:
                with engine.begin() as conn:
                    got = claim(conn, worker=name, lease_seconds=60)
                    if got is None:
                        return
                    finish.end(conn, got.lease, JobStatus.SUCCEEDED, on_end=_record_end)
                claimed[name].append(got.lease.job_id)
        except BaseException as exc:  # reported by the test thread
            errors.append(exc)

    threads = [threading.Thread(target=claimer, args=(name,)) for name in claimed]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    every = claimed["a"] + claimed["b"]
    assert Counter(every).most_common(1)[0][1] == 1 and set(every) == set(ids)
    assert sorted(ENDED) == sorted(ids)


def test_a_job_whose_worker_died_is_claimed_again_after_its_lease_and_resumes_from_its_checkpoint(
    database_url: str, engine: Engine, sessions: sessionmaker[Session]
) -> None:
    [job_id] = _defer(sessions, "echo")
    with engine.begin() as conn:  # the first worker claims it, checkpoints, and dies
        dead = claim(conn, worker="dead", lease_seconds=60)
        assert dead is not None
        renew(conn, dead.lease, 60, {"checkpoint": {"step": 7}})
    assert _work(database_url, {"echo": ECHO}) == 0  # its lease still holds
    with engine.begin() as conn:
        conn.execute(update(Job).where(Job.id == job_id).values(lease_expires_at=utcnow() - timedelta(1)))
    assert _work(database_url, {"echo": ECHO}) == 1
    job, runs = _job(sessions, job_id)
    assert job.status == "succeeded" and job.attempts == 2
    assert job.result == {"payload": {"n": 0}, "resumed_from": {"step": 7}}
    assert [(r.worker, r.outcome) for r in runs] == [("dead", None), ("generic-worker", "succeeded")]


def test_a_failing_task_is_retried_until_it_succeeds_within_its_attempts(
    database_url: str, sessions: sessionmaker[Session]
) -> None:
    [job_id] = _defer(sessions, "flaky", max_attempts=3)
    # No backoff, so the burst worker finds each retry due at once.
    assert _work(database_url, {"flaky": FLAKY}, retry_backoff_seconds=0) == 3
    job, runs = _job(sessions, job_id)
    assert job.status == "succeeded" and job.attempts == 3 and job.result is not None
    assert [r.outcome for r in runs] == ["retry", "retry", "succeeded"]
    assert "flaky on attempt 2" in (job.error or "")  # the last failure is kept
    assert [job_id] == ENDED  # on_end once, at the end


def test_a_task_that_fails_every_attempt_ends_failed_with_its_error(
    database_url: str, sessions: sessionmaker[Session]
) -> None:
    [job_id] = _defer(sessions, "flaky", max_attempts=2)
    assert _work(database_url, {"flaky": FLAKY}, retry_backoff_seconds=0) == 2
    job, runs = _job(sessions, job_id)
    assert job.status == "failed" and job.attempts == 2 and job.result is None
    assert job.error == "failed on attempt 2 of 2: RuntimeError: flaky on attempt 2"
    assert [r.outcome for r in runs] == ["retry", "failed"] and [job_id] == ENDED


def test_a_job_of_a_task_the_worker_does_not_know_fails_naming_the_task(
    database_url: str, sessions: sessionmaker[Session]
) -> None:
    [job_id] = _defer(sessions, "from_a_newer_service", max_attempts=1)
    assert _work(database_url, {"echo": ECHO}) == 1
    job, _ = _job(sessions, job_id)
    assert job.status == "failed" and "'from_a_newer_service'" in (job.error or "")


@pytest.mark.parametrize("state", ["queued", "abandoned"])
def test_cancelling_a_queued_or_abandoned_job_ends_it_at_once_with_its_on_end(
    engine: Engine, sessions: sessionmaker[Session], state: str
) -> None:
    [job_id] = _defer(sessions, "echo")
    if state == "abandoned":  # running, but its worker died and its lease ran out
        with engine.begin() as conn:
            assert claim(conn, worker="dead", lease_seconds=60) is not None
            conn.execute(update(Job).where(Job.id == job_id).values(lease_expires_at=utcnow() - timedelta(1)))
    with transaction(sessions) as session:
        job = session.get(Job, job_id)
        assert job is not None
        cancel(session, job, on_end=_record_end)
    job, _ = _job(sessions, job_id)
    assert job.status == "cancelled" and job.cancel_requested and job.lease_owner is None
    assert [job_id] == ENDED
    with engine.begin() as conn:
        assert claim(conn, worker="w", lease_seconds=60) is None


def test_cancelling_a_running_job_asks_its_worker_and_an_ended_one_is_refused(
    engine: Engine, sessions: sessionmaker[Session]
) -> None:
    [job_id] = _defer(sessions, "echo")
    with engine.begin() as conn:
        running = claim(conn, worker="w", lease_seconds=60)
    assert running is not None
    with transaction(sessions) as session:
        job = session.get(Job, job_id)
        assert job is not None
        assert cancel(session, job, on_end=_record_end).status == "running"
    with engine.begin() as conn:
        assert renew(conn, running.lease, 60) is True  # the worker sees the request at its renewal
        finish.end(conn, running.lease, JobStatus.SUCCEEDED, on_end=_record_end)
    with pytest.raises(AlreadyEnded) as refused, transaction(sessions) as session:
        job = session.get(Job, job_id)
        assert job is not None
        cancel(session, job, on_end=_record_end)
    assert refused.value.status == "succeeded"


def test_the_queue_tables_name_no_domain() -> None:
    columns = {c.name for c in jobs.columns}
    assert columns.isdisjoint(
        {"policy_id", "environment", "epochs", "progress_epoch", "mean_return_10", "seed"}
    )
    assert {f.column.table.name for f in jobs.foreign_keys} <= {"api_keys"}  # who queued it, nothing else
