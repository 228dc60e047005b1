"""Retention: closed decisions past retention are deleted in small batches; the reward history and
the counts read the same afterwards, and a decision still in its window is never deleted."""

from __future__ import annotations

from datetime import timedelta

from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from service.chores.runner import Chore, once, run
from service.chores.schedule import worker_chores
from service.config import Settings
from service.db import make_engine, utcnow
from service.policies.defaults import apply_due_defaults
from service.policies.retention import prune_closed_decisions
from tests.policies.conftest import set_decision_times


def age(database_url: str, column: str, days: float, where: str = "1 = 1") -> None:
    """Move `column` of the decisions matching `where` `days` into the past."""
    set_decision_times(database_url, column, utcnow() - timedelta(days=days), where=where)


def count_rows(database_url: str) -> int:
    engine = create_engine(database_url)
    with engine.connect() as conn:
        n = int(conn.execute(text("SELECT count(*) FROM decisions")).scalar_one())
    engine.dispose()
    return n


def retention(settings: Settings) -> Chore:
    return next(chore for chore in worker_chores(settings) if chore.name == "retention")


def decide(client: TestClient, policy: str) -> str:
    r = client.post(f"/v1/policies/{policy}/decisions", json={"state": [1.0]})
    assert r.status_code == 201, r.text
    decision: str = r.json()["id"]
    return decision


def test_pruning_keeps_history_and_counts_and_spares_open_decisions(
    client: TestClient, settings: Settings, database_url: str
) -> None:
    body = {"template": "hello_world", "reward_wait_seconds": 60, "default_reward": 0.0}
    policy = client.post("/v1/policies", json=body).json()["id"]
    rewarded = [decide(client, policy) for _ in range(7)]
    for i, d in enumerate(rewarded):
        client.post(f"/v1/decisions/{d}/reward", json={"reward": float(i % 3)}).raise_for_status()
    defaulted = [decide(client, policy) for _ in range(4)]
    age(database_url, "activated_at", 1, where="reward IS NULL")
    engine = make_engine(database_url)
    assert once(engine, apply_due_defaults, 100) == 4
    waiting = decide(client, policy)  # still in its window, however old
    age(database_url, "created_at", 400)
    before = client.get(f"/v1/policies/{policy}/rewards", params={"window": 3}).json()
    assert before["count"] == 11 and before["by_source"] == {"client": 7, "default": 4, "episode": 0}
    assert before["decisions"] == 12

    assert once(engine, prune_closed_decisions, 5, retention_days=30) == 5  # small batches
    assert run(engine, retention(settings.model_copy(update={"retention_batch": 5}))) == 6
    assert run(engine, retention(settings)) == 0
    engine.dispose()
    assert count_rows(database_url) == 1  # only the decision still waiting for its reward
    after = client.get(f"/v1/policies/{policy}/rewards", params={"window": 3}).json()
    assert after == before
    ok = client.post(f"/v1/decisions/{waiting}/reward", json={"reward": 1.0})
    assert ok.status_code == 200  # no reward lost for a decision in its window
    gone = client.post(f"/v1/decisions/{rewarded[0]}/reward", json={"reward": 1.0})
    assert gone.status_code == 404  # pruned: its reward is in the history, the decision is no more
    assert defaulted


def test_recent_and_never_rewarded_decisions_stay(client: TestClient, database_url: str) -> None:
    forever = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
    silent = client.post("/v1/policies", json={"template": "hello_world", "reward_wait_seconds": 1}).json()[
        "id"
    ]  # a window and no default: closed once it passes
    recent = decide(client, forever)
    client.post(f"/v1/decisions/{recent}/reward", json={"reward": 1.0}).raise_for_status()
    old_open = decide(client, forever)  # no window: waits forever, never closed
    expired = decide(client, silent)
    age(database_url, "created_at", 400, where=f"id IN ('{old_open}', '{expired}')")
    age(database_url, "activated_at", 1, where=f"id = '{expired}'")
    engine = make_engine(database_url)
    assert once(engine, prune_closed_decisions, 100, retention_days=30) == 1  # the expired one only
    engine.dispose()
    assert count_rows(database_url) == 2
    history = client.get(f"/v1/policies/{silent}/rewards").json()
    assert history["decisions"] == 1 and history["count"] == 0
