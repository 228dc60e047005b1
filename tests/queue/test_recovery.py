"""Crashes, signals, failures and restarts: no job is lost, none runs twice, results stay exact."""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from itertools import pairwise

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session

from service.jobs.models import JobEpoch
from service.queue.models import JobExecution
from service.rl.reinforce import Trainer, TrainingConfig
from tests.conftest import Server, WorkerProcess
from tests.jobs.helpers import ended, wait_for
from tests.waiting import DEADLINE

EPOCHS = 3000


def _executions(database_url: str, job_id: str) -> list[JobExecution]:
    engine = create_engine(database_url)
    with Session(engine) as s:
        rows = list(
            s.scalars(
                select(JobExecution).where(JobExecution.job_id == job_id).order_by(JobExecution.started_at)
            )
        )
    engine.dispose()
    return rows


def _assert_never_two_holders(executions: list[JobExecution]) -> None:
    for before, after in pairwise(executions):
        assert after.started_at >= before.lease_expires_at, "a job was claimed while its lease was held"


def _assert_engine_result(client: TestClient, job: dict[str, object], seed: int) -> None:
    trainer = Trainer(TrainingConfig(environment="puck_world", epochs=EPOCHS), seed=seed)
    records = list(trainer.run())
    theta = client.get(f"/v1/policies/{job['policy_id']}/theta").json()["theta"]
    assert theta == trainer.theta.tolist()
    points = client.get(f"/v1/jobs/{job['id']}/history").json()["points"]
    assert [p["epoch"] for p in points] == list(range(1, EPOCHS + 1))  # none missing, none doubled
    assert points == [
        {"epoch": r.epoch, "return": r.return_, "steps": r.steps, "reached": r.reached} for r in records
    ]


@pytest.mark.slow
def test_sigkill_mid_job_then_a_second_worker_resumes_it_bit_identically(
    client: TestClient, start_worker: Callable[..., WorkerProcess], database_url: str
) -> None:
    job = client.post("/v1/jobs", json={"environment": "puck_world", "epochs": EPOCHS, "seed": 9}).json()
    first = start_worker()
    wait_for(client, job["id"], lambda j: j["progress"]["epoch"] >= 300)
    first.signal(signal.SIGKILL)
    first.wait(5)
    killed_at = client.get(f"/v1/jobs/{job['id']}").json()
    assert killed_at["status"] == "running" and killed_at["progress"]["epoch"] < EPOCHS
    start_worker()
    done = wait_for(client, job["id"], ended)
    assert done["status"] == "succeeded" and done["attempts"] == 2
    _assert_engine_result(client, done, seed=9)
    executions = _executions(database_url, job["id"])
    assert [e.attempt for e in executions] == [1, 2] and executions[1].outcome == "succeeded"
    _assert_never_two_holders(executions)


@pytest.mark.slow
def test_sigterm_mid_job_requeues_it_without_an_attempt_and_another_worker_completes_it(
    client: TestClient, start_worker: Callable[..., WorkerProcess], database_url: str
) -> None:
    job = client.post("/v1/jobs", json={"environment": "puck_world", "epochs": EPOCHS, "seed": 4}).json()
    first = start_worker()
    wait_for(client, job["id"], lambda j: j["progress"]["epoch"] >= 300)
    first.signal(signal.SIGTERM)
    assert first.wait(DEADLINE) == 0  # it ends by itself (a fail-safe deadline, not a speed claim)
    released = client.get(f"/v1/jobs/{job['id']}").json()
    assert released["status"] == "queued" and released["attempts"] == 0
    assert 300 <= released["progress"]["epoch"] < EPOCHS
    assert client.get(f"/v1/jobs/{job['id']}/history").json()["count"] == released["progress"]["epoch"]
    start_worker()
    done = wait_for(client, job["id"], ended)
    assert done["status"] == "succeeded" and done["attempts"] == 1
    _assert_engine_result(client, done, seed=4)
    assert [e.outcome for e in _executions(database_url, job["id"])] == ["released", "succeeded"]


@pytest.mark.slow
def test_a_job_that_always_fails_ends_failed_after_max_attempts_with_its_error(
    client: TestClient, start_worker: Callable[..., WorkerProcess], database_url: str
) -> None:
    job = client.post("/v1/jobs", json={"environment": "hello_world", "epochs": 5, "max_attempts": 3}).json()
    start_worker(command=["-m", "tests.queue.failing_worker"])
    done = wait_for(client, job["id"], ended, timeout=120)
    assert done["status"] == "failed" and done["attempts"] == 3
    assert "failed on attempt 3 of 3" in done["error"] and "injected failure on attempt 3" in done["error"]
    assert [e.outcome for e in _executions(database_url, job["id"])] == ["retry", "retry", "failed"]
    # the policy is free again
    assert client.delete(f"/v1/policies/{done['policy_id']}").status_code == 204


@pytest.mark.slow
def test_restarting_the_api_loses_no_job(database_url: str) -> None:
    api = Server(database_url, args=["--workers", "0"]).start()
    try:
        with httpx.Client(base_url=api.url, timeout=30) as c:
            ids = [
                c.post("/v1/jobs", json={"environment": "hello_world", "epochs": 20, "seed": i}).json()["id"]
                for i in range(10)
            ]
    finally:
        api.stop()
    api = Server(database_url, env={"PGS_POLL_INTERVAL": "0.05"}).start()  # with its default worker
    try:
        with httpx.Client(base_url=api.url, timeout=30) as c:
            assert c.get("/v1/jobs", params={"limit": 100}).json()["total"] == 10
            deadline = time.monotonic() + 180
            while c.get("/v1/jobs", params={"status": "succeeded"}).json()["total"] < 10:
                assert time.monotonic() < deadline, "the restarted service did not finish the jobs"
                time.sleep(0.1)
            for i, job_id in enumerate(ids):
                history = c.get(f"/v1/jobs/{job_id}/history").json()
                trainer = Trainer(TrainingConfig(environment="hello_world", epochs=20), seed=i)
                assert [p["return"] for p in history["points"]] == [r.return_ for r in trainer.run()]
    finally:
        api.stop()


def test_no_epoch_can_be_written_twice(database_url: str) -> None:
    """The history's primary key is (job_id, epoch): a doubled epoch is impossible, not just avoided."""
    assert [c.name for c in JobEpoch.__table__.primary_key.columns] == ["job_id", "epoch"]
