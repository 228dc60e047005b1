"""Two chore runners at once on PostgreSQL: no deadlock, and each row handled by one of them, once.

Every worker process runs every chore, so two retention sweeps do meet. Each takes its decisions
with SKIP LOCKED (disjoint batches), then adds the count of each batch to its policies, waiting for
their row locks. The decisions here are made so that the two batches name the same policies in
opposite orders: counts added in the order a batch names them would make each runner hold a policy
the other waits for, and PostgreSQL would kill one of them (deadlock detected). In id order, one
waits for the other and both finish.
"""

from __future__ import annotations

import threading
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update

from service.chores.runner import run
from service.chores.schedule import worker_chores
from service.config import Settings
from service.db import make_engine, utcnow
from service.policies.models import Decision, Policy

POLICIES = 24


@pytest.mark.slow  # two sweeps racing over many policies: about 3 s
def test_two_runners_at_once_never_deadlock_and_prune_each_decision_once(
    client: TestClient, database_url: str
) -> None:
    if not database_url.startswith("postgresql"):
        pytest.skip("SQLite has one writer: two sweeps never hold locks at the same time")
    policies = [
        client.post("/v1/policies", json={"template": "hello_world"}).json()["id"] for _ in range(POLICIES)
    ]
    decisions: list[str] = []
    for policy in [*policies, *reversed(policies)]:  # the oldest batch in one order, the next in the other
        decision = client.post(f"/v1/policies/{policy}/decisions", json={"state": [1.0]}).json()["id"]
        client.post(f"/v1/decisions/{decision}/reward", json={"reward": 1.0}).raise_for_status()
        decisions.append(decision)
    engine = make_engine(database_url)
    long_ago = utcnow() - timedelta(days=400)
    with engine.begin() as conn:
        for i, decision in enumerate(decisions):
            conn.execute(
                update(Decision)
                .where(Decision.id == decision)
                .values(created_at=long_ago + timedelta(seconds=i))
            )
    settings = Settings(database_url=database_url, retention_batch=POLICIES)
    retention = {chore.name: chore for chore in worker_chores(settings)}["retention"]
    start = threading.Barrier(2)
    pruned: list[int] = []
    errors: list[BaseException] = []

    def runner() -> None:
        start.wait()
        try:
            pruned.append(run(engine, retention))
        except BaseException as exc:  # a deadlock, say: the test reports it
            errors.append(exc)

    threads = [threading.Thread(target=runner) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    assert sum(pruned) == 2 * POLICIES  # each decision pruned once, by one of the runners
    with engine.connect() as conn:
        assert conn.execute(select(Decision.id)).all() == []
        counts = dict(conn.execute(select(Policy.id, Policy.pruned_decisions)).all())
    engine.dispose()
    assert counts == {policy: 2 for policy in policies}
