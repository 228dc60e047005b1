"""Every error a client can cause gets a clear problem+json answer and changes nothing."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from fastapi.testclient import TestClient

from tests.policies.conftest import snapshot

Case = Callable[[TestClient, dict[str, Any]], Any]


@pytest.fixture
def world(client: TestClient) -> dict[str, Any]:
    puck = client.post("/v1/policies", json={"template": "puck_world"}).json()
    hello = client.post("/v1/policies", json={"template": "hello_world"}).json()
    d_puck = client.post(f"/v1/policies/{puck['id']}/decisions", json={"state": [1, 2, 250, 250]}).json()
    d_hello = client.post(f"/v1/policies/{hello['id']}/decisions", json={"state": [1]}).json()
    rewarded = client.post(f"/v1/policies/{hello['id']}/decisions", json={"state": [1]}).json()
    client.post(f"/v1/decisions/{rewarded['id']}/reward", json={"reward": 1})
    return {
        "puck": puck["id"],
        "hello": hello["id"],
        "d_puck": d_puck["id"],
        "d_hello": d_hello["id"],
        "rewarded": rewarded["id"],
    }


def _raw(client: TestClient, path: str, content: str) -> Any:
    return client.post(path, content=content, headers={"content-type": "application/json"})


CASES: dict[str, tuple[int, Case]] = {
    "state of the wrong length": (
        422,
        lambda c, w: c.post(f"/v1/policies/{w['puck']}/decisions", json={"state": [1, 2, 3]}),
    ),
    "NaN in a state": (
        422,
        lambda c, w: _raw(c, f"/v1/policies/{w['puck']}/decisions", '{"state": [NaN, 1, 250, 250]}'),
    ),
    "Infinity in a state": (
        422,
        lambda c, w: _raw(c, f"/v1/policies/{w['puck']}/decisions", '{"state": [Infinity, 1, 250, 250]}'),
    ),
    "NaN reward": (422, lambda c, w: _raw(c, f"/v1/decisions/{w['d_hello']}/reward", '{"reward": NaN}')),
    "-Infinity reward": (
        422,
        lambda c, w: _raw(c, f"/v1/decisions/{w['d_hello']}/reward", '{"reward": -Infinity}'),
    ),
    "reward above 1e6": (
        422,
        lambda c, w: c.post(f"/v1/decisions/{w['d_hello']}/reward", json={"reward": 1e6 + 1}),
    ),
    "reward below -1e6": (
        422,
        lambda c, w: c.post(f"/v1/decisions/{w['d_hello']}/reward", json={"reward": -2e6}),
    ),
    "reward of the wrong type": (
        422,
        lambda c, w: c.post(f"/v1/decisions/{w['d_hello']}/reward", json={"reward": "lots"}),
    ),
    "unknown field": (
        422,
        lambda c, w: c.post(f"/v1/decisions/{w['d_hello']}/reward", json={"reward": 1, "bonus": 2}),
    ),
    "unknown policy for a decision": (
        404,
        lambda c, w: c.post("/v1/policies/nope/decisions", json={"state": [1]}),
    ),
    "unknown policy": (404, lambda c, w: c.get("/v1/policies/00000000-0000-0000-0000-000000000000")),
    "unknown decision": (404, lambda c, w: c.post("/v1/decisions/nope/reward", json={"reward": 1})),
    "decision rewarded twice": (
        409,
        lambda c, w: c.post(f"/v1/decisions/{w['rewarded']}/reward", json={"reward": 1}),
    ),
    "a decision of another policy in a batch": (
        404,
        lambda c, w: c.post(
            f"/v1/policies/{w['hello']}/rewards",
            json={
                "rewards": [
                    {"decision_id": w["d_hello"], "reward": 1},
                    {"decision_id": w["d_puck"], "reward": 1},
                ]
            },
        ),
    ),
    "a rewarded decision in a batch": (
        409,
        lambda c, w: c.post(
            f"/v1/policies/{w['hello']}/rewards",
            json={
                "rewards": [
                    {"decision_id": w["d_hello"], "reward": 1},
                    {"decision_id": w["rewarded"], "reward": 1},
                ]
            },
        ),
    ),
    "one decision twice in a batch": (
        422,
        lambda c, w: c.post(
            f"/v1/policies/{w['hello']}/rewards",
            json={
                "rewards": [
                    {"decision_id": w["d_hello"], "reward": 1},
                    {"decision_id": w["d_hello"], "reward": 1},
                ]
            },
        ),
    ),
    "empty batch": (422, lambda c, w: c.post(f"/v1/policies/{w['hello']}/rewards", json={"rewards": []})),
    "theta of the wrong shape at creation": (
        422,
        lambda c, w: c.post("/v1/policies", json={"template": "puck_world", "theta": [[0.0] * 6]}),
    ),
    "ragged theta": (
        422,
        lambda c, w: c.post("/v1/policies", json={"template": "hello_world", "theta": [[0.0, 1.0]]}),
    ),
    "theta of the wrong shape on import": (
        422,
        lambda c, w: c.put(
            f"/v1/policies/{w['hello']}/theta", json={"theta": [[0.0, 1.0]]}, headers={"If-Match": "1"}
        ),
    ),
    "NaN in an imported theta": (
        422,
        lambda c, w: c.put(
            f"/v1/policies/{w['hello']}/theta",
            content='{"theta": [[0.0, NaN, 1.0]]}',
            headers={"If-Match": "1", "content-type": "application/json"},
        ),
    ),
    "stale If-Match": (
        412,
        lambda c, w: c.put(
            f"/v1/policies/{w['hello']}/theta", json={"theta": [[0.0, 0.0, 1.0]]}, headers={"If-Match": "0"}
        ),
    ),
    "more than 1,000,000 parameters": (
        422,
        lambda c, w: c.post(
            "/v1/policies",
            json={"features": 1001, "heads": [{"name": "h", "actions": [str(i) for i in range(1000)]}]},
        ),
    ),
    "a head with one action": (
        422,
        lambda c, w: c.post(
            "/v1/policies", json={"features": 1, "heads": [{"name": "h", "actions": ["only"]}]}
        ),
    ),
    "duplicate action labels": (
        422,
        lambda c, w: c.post(
            "/v1/policies", json={"features": 1, "heads": [{"name": "h", "actions": ["a", "a"]}]}
        ),
    ),
    "no heads without a template": (422, lambda c, w: c.post("/v1/policies", json={"features": 3})),
    "unknown template": (422, lambda c, w: c.post("/v1/policies", json={"template": "chess"})),
    "negative learning rate": (
        422,
        lambda c, w: c.patch(f"/v1/policies/{w['hello']}", json={"learning_rate": -1}),
    ),
    "puck_direction with a wrong state size": (
        422,
        lambda c, w: c.post("/v1/policies", json={"template": "puck_world", "features": 3}),
    ),
    "a body over the size limit": (
        413,
        lambda c, w: c.post(
            f"/v1/policies/{w['puck']}/decisions",
            content=b'{"state": [' + b"1," * 600_000 + b"1]}",
            headers={"content-type": "application/json"},
        ),
    ),
    "malformed JSON": (400, lambda c, w: _raw(c, f"/v1/policies/{w['puck']}/decisions", '{"state": [1, 2')),
    "limit out of range": (422, lambda c, w: c.get("/v1/policies", params={"limit": 0})),
    "unknown route": (404, lambda c, w: c.get("/v1/nothing-here")),
    "wrong method": (405, lambda c, w: c.delete("/v1/policies")),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_gets_a_problem_and_changes_nothing(
    case: str, client: TestClient, world: dict[str, Any], database_url: str
) -> None:
    status, send = CASES[case]
    before = snapshot(database_url)
    response = send(client, world)
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    problem = response.json()
    assert problem["status"] == status and problem["title"] and problem["type"].startswith("/problems/")
    assert isinstance(problem["detail"], str) and len(problem["detail"]) > 10
    if status in (400, 422) and "errors" in problem:
        assert all("message" in e and "loc" in e for e in problem["errors"])
    assert snapshot(database_url) == before


def test_an_update_that_would_make_theta_non_finite_is_refused(client: TestClient, database_url: str) -> None:
    # phi = 1e300 keeps z finite (theta is 0) but alpha * R * grad pr_a = 1e6 * 1e6 * 2e299 overflows.
    p = client.post(
        "/v1/policies", json={"template": "hello_world", "learning_rate": 1e6, "theta": [[0.0, 0.0, 0.0]]}
    ).json()
    d = client.post(f"/v1/policies/{p['id']}/decisions", json={"state": [1e300]}).json()
    before = snapshot(database_url)
    r = client.post(f"/v1/decisions/{d['id']}/reward", json={"reward": 1e6})
    assert r.status_code == 422 and "non-finite" in r.json()["detail"]
    assert snapshot(database_url) == before
    assert client.get(f"/v1/policies/{p['id']}/theta").json()["theta"] == [[0.0, 0.0, 0.0]]


def test_a_state_whose_logits_overflow_is_refused(client: TestClient, database_url: str) -> None:
    p = client.post("/v1/policies", json={"template": "hello_world", "theta": [[1e10, 0.0, 0.0]]}).json()
    before = snapshot(database_url)
    r = client.post(f"/v1/policies/{p['id']}/decisions", json={"state": [1e300]})
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    assert snapshot(database_url) == before


def test_a_chunked_body_over_the_limit_gets_413(
    client: TestClient, world: dict[str, Any], database_url: str
) -> None:
    before = snapshot(database_url)

    def chunks() -> Any:
        yield b'{"state": ['
        for _ in range(300):
            yield b"1," * 2000
        yield b"1]}"

    r = client.post(
        f"/v1/policies/{world['puck']}/decisions",
        content=chunks(),
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 413 and r.headers["content-type"] == "application/problem+json"
    assert snapshot(database_url) == before
