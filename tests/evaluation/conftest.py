from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from datetime import datetime, timedelta
from typing import Any

import numpy as np
import orjson
from fastapi.testclient import TestClient

from service.db import utcnow
from tests.engines import engine_for


def write_log(
    database_url: str,
    policy_id: str,
    rows: list[dict[str, Any]],
    *,
    start: datetime | None = None,
) -> None:
    """Insert logged, rewarded decisions straight into the table (a test needs thousands fast).

    Each row: state, actions, probability, reward, and optionally allowed, version; created a
    millisecond apart from `start` (default: an hour ago), rewarded a second later."""
    start = start or utcnow() - timedelta(hours=1)
    engine = engine_for(database_url, plain=True)
    sqlite = engine.dialect.name == "sqlite"

    def at(t: datetime) -> Any:
        return t.strftime("%Y-%m-%d %H:%M:%S.%f") if sqlite else t

    mark = "?" if sqlite else "%s"
    js = mark if sqlite else f"CAST({mark} AS JSON)"
    params = []
    for i, r in enumerate(rows):
        created = start + timedelta(milliseconds=i)
        allowed = None if r.get("allowed") is None else orjson.dumps(r["allowed"]).decode()
        params.append(
            (
                str(uuid.uuid4()), policy_id, r.get("version", 0), orjson.dumps(r["state"]).decode(),
                orjson.dumps(r["actions"]).decode(), allowed,
                r["probability"], at(created), at(created), r["reward"], "client",
                at(created + timedelta(seconds=1)),
            )
        )  # fmt: skip
    sql = (
        "INSERT INTO decisions (id, policy_id, policy_version, state, actions, allowed, probability, "
        f"activated_at, created_at, reward, reward_source, rewarded_at, update_version) VALUES ({mark}, "
        f"{mark}, {mark}, {js}, {js}, {js}, {mark}, {mark}, {mark}, {mark}, {mark}, {mark}, 1)"
    )
    raw = engine.raw_connection()
    try:
        cursor = raw.cursor()
        if sqlite:
            cursor.execute("BEGIN IMMEDIATE")
        cursor.executemany(sql, params)
        raw.commit()
    finally:
        raw.close()


def uniform_log(
    n: int, *, seed: int = 0, actions: int = 3, reward_of: Callable[[int], float]
) -> list[dict[str, Any]]:
    """`n` Hello World decisions logged by a uniform policy over `actions`, rewarded by action."""
    rng = np.random.default_rng(seed)
    chosen = rng.integers(0, actions, size=n)
    return [
        {"state": [1.0], "actions": [int(a)], "probability": 1.0 / actions, "reward": reward_of(int(a))}
        for a in chosen
    ]


def wait_for(
    client: TestClient, evaluation_id: str, done: Callable[[dict[str, Any]], bool], timeout: float = 240
) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        evaluation = client.get(f"/v1/evaluations/{evaluation_id}").json()
        if done(evaluation):
            return evaluation
        if time.monotonic() > deadline:
            raise AssertionError(f"evaluation did not get there in {timeout} s: {evaluation}")
        time.sleep(0.05)


def ended(evaluation: dict[str, Any]) -> bool:
    return evaluation["status"] in ("succeeded", "failed", "cancelled")
