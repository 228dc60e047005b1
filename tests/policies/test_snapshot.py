"""`snapshot`, on which every "a refused request changes nothing" check rests, sees the smallest
change of each kind of column: a float's last bit, one byte of theta, a microsecond."""

from __future__ import annotations

import math
from datetime import datetime, timedelta
from typing import Any

from fastapi.testclient import TestClient
from sqlalchemy import text

from tests.engines import engine_for
from tests.policies.conftest import snapshot


def _a_microsecond_later(value: Any) -> Any:
    if isinstance(value, str):  # SQLite keeps the text SQLAlchemy wrote
        return (datetime.fromisoformat(value) + timedelta(microseconds=1)).strftime("%Y-%m-%d %H:%M:%S.%f")
    return value + timedelta(microseconds=1)


def test_a_snapshot_sees_one_ulp_one_byte_and_one_microsecond(client: TestClient, database_url: str) -> None:
    policy = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
    assert client.post(f"/v1/policies/{policy}/decisions", json={"state": [1.0]}).status_code == 201
    first = snapshot(database_url)
    assert snapshot(database_url) == first and first["policies"] and first["decisions"]
    engine = engine_for(database_url, plain=True)
    changes = [
        lambda conn, row: conn.execute(
            text("UPDATE decisions SET probability = :p"), {"p": math.nextafter(row.probability, 2.0)}
        ),
        lambda conn, row: conn.execute(
            text("UPDATE policies SET theta = :t"), {"t": row.theta[:-1] + bytes([row.theta[-1] ^ 1])}
        ),
        lambda conn, row: conn.execute(
            text("UPDATE decisions SET created_at = :t"), {"t": _a_microsecond_later(row.created_at)}
        ),
    ]
    before = first
    for change in changes:
        with engine.begin() as conn:
            row = conn.execute(
                text(
                    "SELECT d.probability, d.created_at, p.theta"
                    " FROM decisions d JOIN policies p ON p.id = d.policy_id"
                )
            ).one()
            change(conn, row)
        after = snapshot(database_url)
        assert after != before
        before = after
