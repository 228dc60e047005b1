"""The writer keeps a policy's arrays between its transactions (service/policies/writes.py,
KeptArrays): a change made elsewhere (an import of theta, a PATCH that resets the learner's state)
must be what the next reward starts from, and a failed transaction must leave nothing kept."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.policies.writes import Decide, DecisionMade, KeptArrays, apply_batch
from service.writes.sql import WriteSql
from service.writes.transactions import WRITER_CACHE_SIZE, WriterConnection

HEADS = [{"name": "action", "actions": ["a", "b", "c"]}]
STATE = [0.5, -1.0]


def make(client: TestClient, **options: Any) -> str:
    body = {"features": 2, "bias": True, "heads": HEADS, "init": {"distribution": "zeros"}, **options}
    r = client.post("/v1/policies", json=body)
    assert r.status_code == 201, r.text
    policy_id: str = r.json()["id"]
    return policy_id


def greedy_reward(client: TestClient, policy: str, reward: float) -> None:
    d = client.post(f"/v1/policies/{policy}/decisions", json={"state": STATE, "mode": "greedy"})
    assert d.status_code == 201, d.text
    r = client.post(f"/v1/decisions/{d.json()['id']}/reward", json={"reward": reward})
    assert r.status_code == 200, r.text


def exported(client: TestClient, policy: str) -> dict[str, Any]:
    out: dict[str, Any] = client.get(f"/v1/policies/{policy}/theta").json()
    return out


def test_an_imported_theta_is_what_the_next_reward_moves(client: TestClient) -> None:
    kept = make(client)
    greedy_reward(client, kept, 1.0)  # the writer now keeps this policy's arrays
    greedy_reward(client, kept, 0.5)
    theta = [[0.3, -0.2, 0.1], [0.0, 0.4, -0.4], [0.2, 0.2, -0.1]]
    version = str(exported(client, kept)["version"])
    r = client.put(f"/v1/policies/{kept}/theta", json={"theta": theta}, headers={"If-Match": version})
    assert r.status_code == 200, r.text
    fresh = make(client, theta=theta)  # the same theta and no learner state, never kept before
    for policy in (kept, fresh):
        greedy_reward(client, policy, 1.0)
    assert exported(client, kept)["theta"] == exported(client, fresh)["theta"]
    assert exported(client, kept)["learner_state"] == exported(client, fresh)["learner_state"]


def test_a_patch_that_resets_the_learner_state_is_seen_by_the_next_reward(client: TestClient) -> None:
    """A PATCH changing the learner's kind resets its state without a new version; back to the
    first kind, the row's version and kinds are those kept, its updated_at is not."""
    kept = make(client)
    greedy_reward(client, kept, 1.0)
    theta = exported(client, kept)["theta"]
    assert exported(client, kept)["learner_state"] is not None
    learner = client.get(f"/v1/policies/{kept}").json()["learner"]
    for body in ({"kind": "policy_gradient"}, learner):
        r = client.patch(f"/v1/policies/{kept}", json={"learner": body})
        assert r.status_code == 200, r.text
    assert exported(client, kept)["learner_state"] is None
    fresh = make(client, theta=theta)
    for policy in (kept, fresh):
        greedy_reward(client, policy, 1.0)
    assert exported(client, kept)["theta"] == exported(client, fresh)["theta"]
    assert exported(client, kept)["learner_state"] == exported(client, fresh)["learner_state"]


def test_a_failed_transaction_leaves_nothing_kept(client: TestClient) -> None:
    engine = client.app.state.engine  # type: ignore[attr-defined]
    connection = WriterConnection(engine)
    sql = connection.begin()
    KeptArrays.of(sql).put("p", (1, "t", None, "none"), (np.zeros((2, 3)), None, None))
    assert connection.kept
    connection.close()  # as the writer does after any error
    assert not connection.kept
    assert KeptArrays.of(WriteSql(None, postgres=False)).entries == {}  # a chore's: nothing shared


def test_the_writers_sqlite_connection_caches_what_it_keeps_and_goes_back_as_it_came(
    client: TestClient,
) -> None:
    """The writer's page cache holds a large policy's row between its transactions
    (transactions.WRITER_CACHE_SIZE); the connection it gives back has the pool's setting again."""
    engine = client.app.state.engine  # type: ignore[attr-defined]
    if engine.dialect.name != "sqlite":
        pytest.skip("SQLite's page cache")
    connection = WriterConnection(engine)
    sql = connection.begin()
    assert sql.cursor.execute("PRAGMA cache_size").fetchone()[0] == WRITER_CACHE_SIZE
    raw = connection._raw.driver_connection  # the driver's connection, which goes back to the pool
    connection.commit()
    connection.close()
    assert raw.execute("PRAGMA cache_size").fetchone()[0] == -2000  # the pool's (SQLite's default)


def test_a_column_changed_elsewhere_is_what_the_next_decision_uses(client: TestClient) -> None:
    """The writer keeps the policy itself after batches that left it unchanged (KeptArrays.live);
    a PATCH of a column without a new version (the exploration floor) is seen by the next decision."""
    policy = make(client, init={"seed": 3})
    body = {"state": STATE, "mode": "greedy"}
    before = client.post(f"/v1/policies/{policy}/decisions", json=body).json()["heads"][0]["probabilities"]
    client.post(f"/v1/policies/{policy}/decisions", json=body)  # a batch that finds the policy kept
    assert min(before) < 0.3
    r = client.patch(f"/v1/policies/{policy}", json={"min_probability": 0.3})
    assert r.status_code == 200, r.text
    after = client.post(f"/v1/policies/{policy}/decisions", json=body).json()["heads"][0]["probabilities"]
    assert min(after) >= 0.3 - 1e-12


def test_the_kept_policy_is_used_only_for_the_same_columns_and_dropped_with_its_arrays() -> None:
    kept, policy = KeptArrays(), object()
    row = {"id": "p", "version": 1, "updated_at": "t", "min_probability": 0.0}
    kept.put("p", (1, "t", None, "none"), (np.zeros((2, 3)), None, None))
    kept.live["p"] = (dict(row), policy)  # type: ignore[assignment]
    assert kept.live_policy(dict(row)) is policy
    assert kept.live_policy({**row, "min_probability": 0.1}) is None
    kept.put("p", (2, "u", None, "none"), (np.zeros((2, 3)), None, None))  # the row written again
    assert kept.live_policy(dict(row)) is None


def test_a_batch_reads_no_policy_row_when_no_row_changed_since_the_last(client: TestClient) -> None:
    """SQLite: a batch of the connection that kept a policy reads its row again only when a row of
    the database changed since (KeptArrays.mark): another connection's commit, or another write of
    this one; what it then reads is what it decides with."""
    engine = client.app.state.engine  # type: ignore[attr-defined]
    if engine.dialect.name != "sqlite":
        pytest.skip("SQLite's change counters; PostgreSQL's SELECT also locks the row")
    policy = make(client, init={"seed": 3})
    connection = WriterConnection(engine)
    rng = np.random.default_rng(0)

    def batch() -> tuple[list[str], list[float]]:
        sql = connection.begin()
        statements: list[str] = []
        sql.cursor.connection.set_trace_callback(statements.append)
        try:
            [made] = apply_batch([Decide(policy, STATE, greedy=True, record=True)], sql, rng)
        finally:
            sql.cursor.connection.set_trace_callback(None)
        connection.commit()
        assert isinstance(made, DecisionMade)
        return [s for s in statements if "FROM policies" in s], made.heads[0].probabilities

    try:
        assert batch()[0]  # the first: read
        reads, before = batch()
        assert not reads and min(before) < 0.25  # nothing changed: the kept policy as it is
        assert client.patch(f"/v1/policies/{policy}", json={"min_probability": 0.33}).status_code == 200
        reads, after = batch()
        assert reads and min(after) >= 0.33 - 1e-12  # another connection's write
        assert not batch()[0]
        sql = connection.begin()  # this connection's own write, outside the policies' batches
        sql.cursor.execute("UPDATE policies SET min_probability = 0.3 WHERE id = ?", (policy,))
        connection.commit()
        reads, after = batch()
        assert reads and 0.3 - 1e-12 <= min(after) < 0.33 - 1e-12
    finally:
        connection.close()
