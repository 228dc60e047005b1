"""The workers' chores serve both APIs: one default-reward chore closes the reward windows of /v1
decisions and of Personalizer events alike, each exactly once."""

from __future__ import annotations

from datetime import timedelta

from fastapi.testclient import TestClient
from sqlalchemy import select, update

from service.chores.runner import run
from service.chores.schedule import worker_chores
from service.config import Settings
from service.db import make_engine, utcnow
from service.personalizer.models import PersonalizerEvent
from tests.personalizer.conftest import BASE, configure, rank_body
from tests.policies.conftest import set_decision_times


def test_one_default_reward_chore_closes_the_windows_of_both_apis_once(
    client: TestClient, settings: Settings, database_url: str
) -> None:
    body = {"template": "hello_world", "reward_wait_seconds": 60, "default_reward": 0.5}
    policy = client.post("/v1/policies", json=body).json()["id"]
    decision = client.post(f"/v1/policies/{policy}/decisions", json={"state": [1.0]}).json()["id"]
    set_decision_times(database_url, "activated_at", utcnow() - timedelta(hours=1))
    configure(client, rewardWaitTime="PT1M", defaultReward=-0.5)
    client.post(f"{BASE}/rank", json=rank_body(eventId="shown"))
    engine = make_engine(database_url)
    with engine.begin() as conn:
        conn.execute(update(PersonalizerEvent).values(due_at=utcnow() - timedelta(seconds=1)))
    default_rewards = {chore.name: chore for chore in worker_chores(settings)}["default_rewards"]

    assert run(engine, default_rewards) == 2
    assert run(engine, default_rewards) == 0  # once
    with engine.connect() as conn:
        event = conn.execute(select(PersonalizerEvent.applied_reward, PersonalizerEvent.reward_source)).one()
    engine.dispose()
    assert tuple(event) == (-0.5, "default")
    late = client.post(f"/v1/decisions/{decision}/reward", json={"reward": 1.0})
    assert late.status_code == 409 and "default" in late.json()["detail"]
    assert client.get(f"/v1/policies/{policy}/rewards").json()["by_source"]["default"] == 1
