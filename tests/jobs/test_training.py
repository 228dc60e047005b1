"""Jobs trained by real worker processes give what the engine gives, and can be followed and cancelled."""

from __future__ import annotations

import json
from collections.abc import Callable

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from service.db import make_engine
from service.queue.models import JobExecution
from service.rl.reinforce import Trainer, TrainingConfig
from tests.conftest import Server, WorkerProcess
from tests.jobs.helpers import ended, wait_for


@pytest.mark.slow
def test_seeded_puck_world_job_gives_the_engines_theta_and_history(
    client: TestClient, start_worker: Callable[..., WorkerProcess]
) -> None:
    job = client.post("/v1/jobs", json={"environment": "puck_world", "epochs": 300, "seed": 42}).json()
    start_worker()
    done = wait_for(client, job["id"], ended)
    assert done["status"] == "succeeded" and done["attempts"] == 1 and done["error"] is None
    assert done["progress"] == {"epoch": 300, "epochs": 300} and done["remaining_seconds"] == 0

    trainer = Trainer(TrainingConfig(environment="puck_world", epochs=300), seed=42)
    records = list(trainer.run())
    theta = client.get(f"/v1/policies/{done['policy_id']}/theta").json()["theta"]
    assert theta == trainer.theta.tolist()
    points = client.get(f"/v1/jobs/{job['id']}/history").json()["points"]
    assert points == [
        {"epoch": r.epoch, "return": r.return_, "steps": r.steps, "reached": r.reached} for r in records
    ]
    assert done["mean_return_10"] == records[-1].mean_return_10
    windows = client.get(f"/v1/jobs/{job['id']}/history", params={"window": 10}).json()["points"]
    assert len(windows) == 30 and windows[0]["epoch"] == 10
    assert abs(windows[-1]["mean_return"] - records[-1].mean_return_10) < 1e-9
    csv_text = client.get(f"/v1/jobs/{job['id']}/history", headers={"Accept": "text/csv"}).text
    assert len(csv_text.splitlines()) == 301
    # the finished job's policy takes rewards again
    d = client.post(f"/v1/policies/{done['policy_id']}/decisions", json={"state": [1, 2, 250, 250]}).json()
    assert client.post(f"/v1/decisions/{d['id']}/reward", json={"reward": 1}).status_code == 200


@pytest.mark.slow
def test_running_job_is_cancelled_within_a_second_and_keeps_its_history(
    client: TestClient, start_worker: Callable[..., WorkerProcess]
) -> None:
    job = client.post("/v1/jobs", json={"environment": "puck_world", "epochs": 200_000, "seed": 1}).json()
    start_worker()
    wait_for(client, job["id"], lambda j: j["progress"]["epoch"] > 0)
    assert client.post(f"/v1/jobs/{job['id']}/cancel").json()["cancel_requested"] is True
    done = wait_for(client, job["id"], ended, timeout=1.5)
    assert done["status"] == "cancelled"
    history = client.get(f"/v1/jobs/{job['id']}/history").json()
    assert history["count"] == done["progress"]["epoch"] > 0
    assert [p["epoch"] for p in history["points"]] == list(range(1, history["count"] + 1))
    assert client.post(f"/v1/jobs/{job['id']}/cancel").status_code == 200
    assert client.delete(f"/v1/policies/{done['policy_id']}").status_code == 204


@pytest.mark.slow
def test_event_stream_reports_progress_and_closes_with_the_final_job(database_url: str) -> None:
    server = Server(database_url, env={"PGS_CHECKPOINT_INTERVAL": "0.2", "PGS_POLL_INTERVAL": "0.05"})
    server.start()
    try:
        with httpx.Client(base_url=server.url, timeout=60) as c:
            job = c.post("/v1/jobs", json={"environment": "puck_world", "epochs": 1500, "seed": 2}).json()
            events: list[tuple[str, dict[str, object]]] = []
            with c.stream("GET", f"/v1/jobs/{job['id']}/events") as r:
                assert r.headers["content-type"].startswith("text/event-stream")
                name = ""
                for line in r.iter_lines():
                    if line.startswith("event: "):
                        name = line.removeprefix("event: ")
                    elif line.startswith("data: "):
                        events.append((name, json.loads(line.removeprefix("data: "))))
        assert events[-1][0] == "end" and events[-1][1]["status"] == "succeeded"
        assert all(name == "progress" for name, _ in events[:-1]) and len(events) >= 2
        epochs = [e["progress"]["epoch"] for _, e in events]  # type: ignore[index]
        assert epochs == sorted(epochs) and epochs[-1] == 1500
    finally:
        server.stop()


@pytest.mark.slow
def test_diverging_job_fails_at_once_naming_epoch_and_learning_rate_and_keeps_finite_theta(
    client: TestClient, start_worker: Callable[..., WorkerProcess], database_url: str
) -> None:
    # logits phi @ theta overflow to inf, the probabilities become NaN, the first update is not finite
    huge = [[1.7e308] * 6, [1.7e308] * 6]
    source = client.post("/v1/policies", json={"template": "puck_world", "theta": huge})
    assert source.status_code == 201, source.text
    job = client.post(
        "/v1/jobs",
        json={"environment": "puck_world", "epochs": 50, "seed": 3, "from_policy": source.json()["id"]},
    ).json()
    start_worker()
    done = wait_for(client, job["id"], ended)
    assert done["status"] == "failed" and done["attempts"] == 1  # not retried
    assert "diverged at epoch 1" in done["error"] and "learning rate 0.5" in done["error"]
    assert done["progress"]["epoch"] == 0
    assert client.get(f"/v1/jobs/{job['id']}/history").json()["count"] == 0
    # the job's policy keeps its last finite theta: the starting one, unchanged by the failed update
    theta = client.get(f"/v1/policies/{done['policy_id']}/theta").json()["theta"]
    assert theta == huge
    engine = make_engine(database_url)
    with engine.connect() as conn:
        outcomes = conn.scalars(select(JobExecution.outcome).where(JobExecution.job_id == job["id"])).all()
    engine.dispose()
    assert outcomes == ["failed"]  # one execution: divergence is not an error to retry
