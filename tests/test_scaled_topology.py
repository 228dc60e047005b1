"""The production topology without Docker, on PostgreSQL: 2 API processes, 3 worker processes,
two API keys. 60 jobs go in through both APIs while clients send rewards through both; mid-run
one worker is SIGKILLed while it holds a job and one API process restarted. Every job succeeds
exactly once, with every epoch once; every reward is applied exactly once. The test also checks
that both failures were met: the killed worker's job was resumed by another (more executions
than jobs) and clients retried requests on the other API while one was down.

The figures (jobs, rewards, elapsed time, what was retried) are printed and written to
artifacts/scaled-topology.json.
"""

from __future__ import annotations

import itertools
import json
import signal
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine, text

from service.auth.keys import create_key
from service.db import make_engine, make_sessionmaker, transaction
from service.rl.reinforce import Trainer, TrainingConfig
from tests.conftest import Server, WorkerProcess

pytestmark = pytest.mark.slow  # 2 APIs, 3 workers and 60 jobs: about 2 minutes

JOBS, EPOCHS = 60, 200
ROOT = Path(__file__).resolve().parent.parent
API_ENV = {"PGS_AUTH": "required", "PGS_MAX_ACTIVE_JOBS_PER_KEY": "64"}


@dataclass
class Tally:
    rewarded: dict[str, set[str]] = field(default_factory=dict)  # policy -> decisions rewarded (200)
    confirmed_by_409: int = 0  # a retried reward whose first attempt had been applied
    transport_retries: int = 0  # requests repeated because an API went away mid-request
    decisions: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


class Apis:
    """Round-robin over the API processes; a request that meets a restarting one goes to the next."""

    def __init__(self, servers: list[Server], token: str) -> None:
        self.servers = servers
        self.headers = {"Authorization": f"Bearer {token}"}
        self.turn = itertools.count()

    def request(self, method: str, path: str, tally: Tally | None = None, **kwargs: Any) -> httpx.Response:
        for attempt in range(200):
            server = self.servers[next(self.turn) % len(self.servers)]
            try:
                return httpx.request(method, server.url + path, headers=self.headers, timeout=30, **kwargs)
            except httpx.TransportError:
                if tally is not None:
                    with tally.lock:
                        tally.transport_retries += 1
                time.sleep(0.05 * min(attempt + 1, 10))
        raise AssertionError(f"{method} {path}: no API answered")


def reward_loop(apis: Apis, policy: str, tally: Tally, stop: threading.Event) -> None:
    """Decide, then reward, each through whichever API is next; a reward that met a dying API is
    sent again: 200 means applied now, 409 means the first attempt had been applied."""
    while not stop.is_set():
        decision = apis.request("POST", f"/v1/policies/{policy}/decisions", tally, json={"state": [1.0]})
        assert decision.status_code == 201, decision.text
        decision_id = decision.json()["id"]
        reward = 1.0 if decision.json()["heads"][0]["label"] == "right" else -1.0
        first = True
        while True:
            try:
                server = apis.servers[next(apis.turn) % len(apis.servers)]
                r = httpx.post(f"{server.url}/v1/decisions/{decision_id}/reward", json={"reward": reward},
                               headers=apis.headers, timeout=30)  # fmt: skip
            except httpx.TransportError:
                with tally.lock:
                    tally.transport_retries += 1
                first = False
                time.sleep(0.05)
                continue
            assert r.status_code in ((200,) if first else (200, 409)), r.text
            with tally.lock:
                tally.decisions += 1
                tally.rewarded.setdefault(policy, set()).add(decision_id)
                tally.confirmed_by_409 += r.status_code == 409
            break


def _statuses(url: str) -> dict[str, int]:
    engine = create_engine(url)
    with engine.connect() as conn:
        rows = conn.execute(text("SELECT status, count(*) FROM jobs GROUP BY status")).all()
    engine.dispose()
    return {status: count for status, count in rows}


def _held_by(url: str, worker: WorkerProcess) -> list[str]:
    """The jobs whose execution by `worker` has not ended: the ones it holds (or held when it died)."""
    engine = create_engine(url)
    with engine.connect() as conn:
        rows = conn.execute(
            text("SELECT job_id FROM job_executions WHERE worker = :w AND ended_at IS NULL"),
            {"w": f"{socket.gethostname()}:{worker.pid}"},  # the worker's name (service/queue/worker.py)
        ).all()
    engine.dispose()
    return [r[0] for r in rows]


def _wait_for_retries(tally: Tally, above: int, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while tally.transport_retries <= above:
        assert time.monotonic() < deadline, f"no client met the stopped API in {timeout} s"
        time.sleep(0.05)


@pytest.fixture
def topology(database_url: str) -> Iterator[tuple[list[Server], list[WorkerProcess], list[str]]]:
    if not database_url.startswith("postgresql"):
        pytest.skip("the scaled topology is PostgreSQL's: several API processes and workers on one database")
    engine = make_engine(database_url)
    with transaction(make_sessionmaker(engine)) as session:
        tokens = [create_key(session, name).token for name in ("tenant-a", "tenant-b")]
    engine.dispose()
    servers = [Server(database_url, env=API_ENV, args=["--workers", "0"]).start() for _ in range(2)]
    workers = [WorkerProcess(database_url).start() for _ in range(3)]
    try:
        yield servers, workers, tokens
    finally:
        for worker in workers:
            worker.stop()
        for server in servers:
            server.stop()


def test_two_apis_three_workers_a_killed_worker_and_a_restarted_api_lose_nothing(
    topology: tuple[list[Server], list[WorkerProcess], list[str]], database_url: str
) -> None:
    servers, workers, tokens = topology
    tenants = [Apis(servers, token) for token in tokens]
    tally, stop = Tally(), threading.Event()
    started = time.monotonic()

    policies = [
        t.request("POST", "/v1/policies", json={"template": "hello_world"}).json()["id"] for t in tenants
    ]
    clients = [
        threading.Thread(target=reward_loop, args=(tenants[i % 2], policies[i % 2], tally, stop), daemon=True)
        for i in range(4)
    ]
    for client in clients:
        client.start()

    jobs: dict[str, tuple[int, int]] = {}  # job id -> (tenant, seed)
    for seed in range(JOBS):
        body = {"environment": "puck_world", "epochs": EPOCHS, "seed": seed}
        r = tenants[seed % 2].request("POST", "/v1/jobs", tally, json=body)
        assert r.status_code == 202, r.text
        jobs[r.json()["id"]] = (seed % 2, seed)

    killed_jobs: list[str] = []
    restarted = False
    deadline = time.monotonic() + 300
    while (done := _statuses(database_url).get("succeeded", 0)) < JOBS:
        assert time.monotonic() < deadline, f"only {done} of {JOBS} jobs succeeded"
        if not killed_jobs and done >= JOBS // 4 and _held_by(database_url, workers[0]):
            workers[0].signal(signal.SIGKILL)  # in the middle of a job: it holds one
            workers[0].wait(10)
            # a job's last transaction claims the next, so a worker with jobs left to claim always holds one
            killed_jobs = _held_by(database_url, workers[0])
            assert killed_jobs, "the killed worker held no job: nothing to resume"
        if killed_jobs and not restarted and done >= JOBS // 2:
            retries_before = tally.transport_retries
            servers[1].stop()  # graceful: requests in flight finish; clients meanwhile use the other
            _wait_for_retries(tally, above=retries_before)  # a client met the stopped API, went on
            servers[1] = Server(
                database_url, env=API_ENV, args=["--workers", "0"], port=servers[1].port
            ).start()
            restarted = True
        time.sleep(0.2)
    elapsed = time.monotonic() - started
    stop.set()
    for client in clients:
        client.join(60)
    assert killed_jobs and restarted

    engine = create_engine(database_url)
    with engine.connect() as conn:
        rows = conn.execute(
            text(
                "SELECT j.id, j.status, j.attempts, count(h.epoch), count(DISTINCT h.epoch), min(h.epoch), "
                "max(h.epoch) FROM jobs j LEFT JOIN job_history h ON h.job_id = j.id GROUP BY j.id"
            )
        ).all()
        successes = dict(
            conn.execute(
                text(
                    "SELECT job_id, count(*) FROM job_executions WHERE outcome = 'succeeded' GROUP BY job_id"
                )
            ).all()
        )
        executions = conn.execute(text("SELECT count(*) FROM job_executions")).scalar_one()
        versions = dict(
            conn.execute(text("SELECT id, version FROM policies WHERE template = 'hello_world'")).all()
        )
        applied = {
            policy: {r[0] for r in conn.execute(
                text("SELECT id FROM decisions WHERE policy_id = :p AND reward IS NOT NULL"), {"p": policy}
            )}
            for policy in policies
        }  # fmt: skip
        thetas = {
            r[0]: r[1]
            for r in conn.execute(
                text("SELECT j.job_id, p.theta FROM training_jobs j JOIN policies p ON p.id = j.policy_id")
            )
        }
    engine.dispose()

    assert {r[0] for r in rows} == set(jobs)
    for job_id, status, _attempts, points, distinct, first, last in rows:
        assert status == "succeeded", job_id
        assert (points, distinct, first, last) == (EPOCHS, EPOCHS, 1, EPOCHS), job_id  # every epoch once
        assert successes.get(job_id) == 1, job_id  # succeeded exactly once
    retried = [r[0] for r in rows if r[2] > 1]
    assert executions > JOBS, f"no job was resumed after the SIGKILL: {executions} executions, {JOBS} jobs"
    assert set(killed_jobs) <= set(retried), (
        f"the jobs the killed worker held, {killed_jobs}, were not claimed again: retried {retried}"
    )
    assert tally.transport_retries > 0, "no request was retried on the other API during the restart"
    for job_id in retried:  # a job resumed after the kill ends exactly where an uninterrupted run does
        trainer = Trainer(TrainingConfig(environment="puck_world", epochs=EPOCHS), seed=jobs[job_id][1])
        for _ in trainer.run():
            pass
        assert bytes(thetas[job_id]) == trainer.theta.astype("<f8").tobytes(), job_id
    for policy in policies:
        assert applied[policy] == tally.rewarded[policy]  # none lost, none extra
        assert versions[policy] == len(tally.rewarded[policy])  # each applied exactly once

    figures = {
        "api_processes": 2, "worker_processes": 3, "jobs": JOBS, "epochs_per_job": EPOCHS,
        "rewards_applied": sum(len(s) for s in tally.rewarded.values()),
        "elapsed_seconds": round(elapsed, 1), "jobs_retried_after_the_kill": len(retried),
        "job_executions": executions, "rewards_confirmed_by_409_on_retry": tally.confirmed_by_409,
        "requests_retried_on_another_api": tally.transport_retries,
    }  # fmt: skip
    print("\nscaled topology:", json.dumps(figures))
    (ROOT / "artifacts").mkdir(exist_ok=True)
    (ROOT / "artifacts" / "scaled-topology.json").write_text(json.dumps(figures, indent=2) + "\n")
