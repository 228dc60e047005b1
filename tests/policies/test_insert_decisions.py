"""The writer's INSERT of decisions stores each row as given, whatever the shape of its block.

On SQLite the statement binds the shared policy, version and time once and the NULLs of a
column given for some rows only as sentinels (repository._insert_sqlite_sql); on PostgreSQL it
binds each column as one array (repository._insert_postgres_sql). Both must store exactly the
rows `NewDecisions.rows` gives."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from itertools import repeat
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from service.db import make_engine
from service.policies.repository import INSERT_ROWS, NewDecisions, insert_decisions, stored_time
from service.policies.writes import time_ordered_ids
from service.writes.transactions import WriterConnection
from tests.policies.episode_helpers import start

NOW = datetime(2026, 12, 16, 9, 30, 15, 123456, tzinfo=UTC)


def _block(policy: str, n: int, shape: str, episodes: list[str]) -> NewDecisions:
    ids = time_ordered_ids(n)
    states, actions = [f"[{i}.5]" for i in range(n)], [f"[{i % 2}]" for i in range(n)]
    pr = [1.0 / (i + 2) for i in range(n)]
    if shape == "plain":
        return NewDecisions(policy, 3, ids, states, actions, pr)
    if shape == "deferred":
        return NewDecisions(policy, 3, ids, states, actions, pr, active=False, mode="greedy")
    allowed: list[str | None] = [None if i % 2 else "[[0]]" for i in range(n)]
    episode_ids: list[str | None] = [episodes[i % 2] if i % 3 == 0 else None for i in range(n)]
    steps: list[int | None] = [None if e is None else i for i, e in enumerate(episode_ids)]
    active = [e is None and i % 4 != 1 for i, e in enumerate(episode_ids)]
    modes = ["greedy" if i % 5 == 2 else "sample" for i in range(n)]
    return NewDecisions(policy, 3, ids, states, actions, pr, allowed, episode_ids, steps, active, modes)


def _stored(database_url: str, ids: list[str]) -> list[tuple[Any, ...]]:
    engine = create_engine(database_url)
    with engine.connect() as conn:
        rows = conn.execute(
            text(
                "SELECT id, policy_id, policy_version, state, actions, allowed, probability, episode_id, "
                "step, activated_at, created_at, mode FROM decisions"
            )
        ).all()
    engine.dispose()

    def plain(column: int, value: Any) -> Any:  # PostgreSQL gives JSON decoded, SQLite times as text
        if value is None:
            return None
        if column in (3, 4, 5):
            return json.dumps(value if isinstance(value, list) else json.loads(value))
        return stored_time(value) if column in (9, 10) else value

    by_id = {r[0]: tuple(plain(k, v) for k, v in enumerate(r)) for r in rows}
    return [by_id[i] for i in ids]


def _rows(block: NewDecisions, now: Any) -> list[tuple[Any, ...]]:
    """The rows the block stands for, in the INSERT's column order."""
    n = len(block.ids)
    active = [block.active] * n if isinstance(block.active, bool) else block.active
    modes = repeat(block.mode) if isinstance(block.mode, str) else block.mode
    return list(zip(
        block.ids, repeat(block.policy_id), repeat(block.policy_version), block.states, block.actions,
        repeat(None) if block.allowed is None else block.allowed, block.probabilities,
        repeat(None) if block.episode_ids is None else block.episode_ids,
        repeat(None) if block.steps is None else block.steps, [now if a else None for a in active],
        repeat(now), modes, strict=False,
    ))  # fmt: skip


def _as_given(block: NewDecisions) -> list[tuple[Any, ...]]:
    """The rows the block stands for, texts normalised as the database hands JSON back."""
    return [
        tuple(json.dumps(json.loads(v)) if 3 <= k <= 5 and v is not None else v for k, v in enumerate(row))
        for row in _rows(block, NOW)
    ]


@pytest.mark.parametrize(
    ("shape", "n"),
    [("plain", 1), ("plain", 256), ("deferred", 7), ("mixed", 30), ("mixed", INSERT_ROWS + 5)],
)
def test_every_block_shape_is_stored_row_for_row(
    shape: str, n: int, client: TestClient, database_url: str
) -> None:
    body = {"features": 1, "heads": [{"name": "a", "actions": ["x", "y"]}]}
    policy = client.post("/v1/policies", json=body).json()["id"]
    episodes = [start(client, policy), start(client, policy)]
    blocks = [_block(policy, n, shape, episodes), _block(policy, 3, "plain", episodes)]
    connection = WriterConnection(make_engine(database_url))
    with connection.transaction() as sql:
        insert_decisions(sql, blocks, sql.time_param(NOW))
    connection.close()
    for block in blocks:
        assert _stored(database_url, block.ids) == _as_given(block)
