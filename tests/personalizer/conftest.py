from __future__ import annotations

import threading
import uuid
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from service.config import Settings
from service.personalizer.models import PersonalizerEvent
from service.personalizer.service import Personalizer
from service.queue.models import JobExecution
from service.queue.worker import Worker
from service.tasks import WORKER_TASKS
from tests.conftest import Server
from tests.engines import engine_for

BASE = "/personalizer/v1.0"
KEY_HEADER = "Ocp-Apim-Subscription-Key"


@pytest.fixture
def loops(database_url: str) -> Personalizer:
    """The same loops as the client's, to close reward windows at a chosen time (the workers' chore)."""
    return Personalizer(engine_for(database_url))


@pytest.fixture
def secured_server(database_url: str) -> Iterator[Server]:
    """A real `pgs serve` with API keys required, whose worker closes reward windows every 0.2 s."""
    env = {"PGS_AUTH": "required", "PGS_DEFAULT_REWARD_INTERVAL_SECONDS": "0.2"}
    srv = Server(database_url, env=env).start()
    try:
        yield srv
    finally:
        srv.stop()


def run_one(loops: Personalizer, **settings: Any) -> str | None:
    """One job worked by a real worker (the queue's loop, `pgs worker`'s tasks, burst mode, in a
    thread of its own so that it installs no signal handler here): the id of the job it ran, or
    None when nothing was claimable."""
    url = loops.engine.url.render_as_string(hide_password=False)
    name = f"test-worker-{uuid.uuid4().hex[:8]}"
    worker = Worker(Settings(database_url=url, **settings), WORKER_TASKS, name=name)
    thread = threading.Thread(target=worker.run, kwargs={"burst": True, "max_jobs": 1}, name=name)
    thread.start()
    thread.join()
    with loops.sessions() as session:
        return session.scalar(select(JobExecution.job_id).where(JobExecution.worker == name))


def event_count(loops: Personalizer) -> int:
    """How many rank events are logged, of every loop."""
    with loops.sessions() as session:
        return int(session.scalar(select(func.count()).select_from(PersonalizerEvent)) or 0)


def assert_error(response: Any, status: int, code: str, words: str = "") -> None:
    """`response` is Personalizer's error `code` with `status`, its message containing `words`."""
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert error["code"] == code
    assert words in error["message"], error["message"]


def actions(*ids: str) -> list[dict[str, Any]]:
    return [{"id": i, "features": [{"topic": i}, {"size": {"n": float(k + 1)}}]} for k, i in enumerate(ids)]


def rank_body(**extra: Any) -> dict[str, Any]:
    return {"contextFeatures": [{"user": {"type": "a"}}], "actions": actions("x", "y", "z"), **extra}


def configure(client: TestClient, **changes: Any) -> dict[str, Any]:
    body = {
        "rewardWaitTime": "PT10M",
        "defaultReward": 0.0,
        "rewardAggregation": "earliest",
        "explorationPercentage": 20,
        "logRetentionDays": 90,
        **changes,
    }
    response = client.put(f"{BASE}/configurations/service", json=body)
    assert response.status_code == 200, response.text
    out: dict[str, Any] = response.json()
    return out
