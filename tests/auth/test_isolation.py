"""With PGS_AUTH=required, a key sees and changes only what it created; every other key gets 404
(existence does not leak) on every endpoint, and lists show one's own rows only."""

from __future__ import annotations

from collections.abc import Callable

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from starlette.requests import Request

from service.app import create_app
from service.auth.caller import caller_of
from service.config import Settings
from service.errors import Unauthorized
from service.policies.models import Decision, Policy
from tests.auth.conftest import bearer
from tests.engines import engine_for


def _counts(database_url: str) -> tuple[int, int, int, int]:
    with engine_for(database_url, plain=True).connect() as conn:
        policies = conn.scalar(select(func.count()).select_from(Policy))
        versions = conn.scalar(select(func.sum(Policy.version)))
        decisions = conn.scalar(select(func.count()).select_from(Decision))
        rewarded = conn.scalar(select(func.count()).select_from(Decision).where(Decision.reward.is_not(None)))
    return (policies or 0, versions or 0, decisions or 0, rewarded or 0)


def test_another_key_gets_404_on_every_endpoint_and_changes_nothing(
    secured: TestClient, make_key: Callable[[str], str], database_url: str
) -> None:
    alice, bob = bearer(make_key("alice")), bearer(make_key("bob"))
    hello = secured.post("/v1/policies", json={"template": "hello_world"}, headers=alice).json()
    puck = secured.post("/v1/policies", json={"template": "puck_world"}, headers=alice).json()
    job = secured.post("/v1/jobs", json={"environment": "hello_world", "epochs": 5}, headers=alice).json()
    decision = secured.post(
        f"/v1/policies/{hello['id']}/decisions", json={"state": [1]}, headers=alice
    ).json()
    theta = secured.get(f"/v1/policies/{hello['id']}/theta", headers=alice).json()["theta"]
    before = _counts(database_url)

    p, d, j = hello["id"], decision["id"], job["id"]
    attempts = [
        ("GET", f"/v1/policies/{p}", None, {}),
        ("PATCH", f"/v1/policies/{p}", {"name": "mine now"}, {}),
        ("DELETE", f"/v1/policies/{p}", None, {}),
        ("GET", f"/v1/policies/{p}/theta", None, {}),
        ("PUT", f"/v1/policies/{p}/theta", {"theta": theta}, {"If-Match": "0"}),
        ("POST", f"/v1/policies/{p}/decisions", {"state": [1]}, {}),
        ("POST", f"/v1/policies/{p}/decisions", {"state": [1], "record": False}, {}),
        ("POST", f"/v1/decisions/{d}/reward", {"reward": 1}, {}),
        ("POST", f"/v1/policies/{p}/rewards", {"rewards": [{"decision_id": d, "reward": 1}]}, {}),
        ("GET", f"/v1/policies/{p}/rewards", None, {}),
        ("GET", f"/v1/policies/{puck['id']}/rollout", None, {}),
        ("GET", f"/v1/jobs/{j}", None, {}),
        ("GET", f"/v1/jobs/{j}/history", None, {}),
        ("GET", f"/v1/jobs/{j}/events", None, {}),
        ("POST", f"/v1/jobs/{j}/cancel", None, {}),
        ("POST", "/v1/jobs", {"environment": "puck_world", "epochs": 5, "from_policy": puck["id"]}, {}),
    ]
    for method, path, body, headers in attempts:
        r = secured.request(method, path, json=body, headers={**bob, **headers})
        assert r.status_code == 404, (method, path, r.status_code, r.text)
        assert r.headers["content-type"] == "application/problem+json"
        assert "There is no" in r.json()["detail"]

    # Bob's lists are empty, and nothing of Alice's changed.
    assert secured.get("/v1/policies", headers=bob).json()["total"] == 0
    assert secured.get("/v1/jobs", headers=bob).json()["total"] == 0
    assert _counts(database_url) == before
    assert secured.get(f"/v1/jobs/{j}", headers=alice).json()["cancel_requested"] is False
    # A batch mixing Bob's own decision with Alice's is refused as a whole.
    mine = secured.post("/v1/policies", json={"template": "hello_world"}, headers=bob).json()
    own = secured.post(f"/v1/policies/{mine['id']}/decisions", json={"state": [1]}, headers=bob).json()
    batch = {"rewards": [{"decision_id": own["id"], "reward": 1}, {"decision_id": d, "reward": 1}]}
    assert secured.post(f"/v1/policies/{mine['id']}/rewards", json=batch, headers=bob).status_code == 404
    assert secured.get(f"/v1/policies/{mine['id']}", headers=bob).json()["version"] == 0

    # Alice still has everything, and her lists show only hers.
    listed = secured.get("/v1/policies", headers=alice).json()
    job_policy = job["policy_id"]
    assert {x["id"] for x in listed["items"]} == {hello["id"], puck["id"], job_policy}
    assert [x["id"] for x in secured.get("/v1/jobs", headers=alice).json()["items"]] == [j]
    assert secured.post(f"/v1/decisions/{d}/reward", json={"reward": 1}, headers=alice).status_code == 200
    assert secured.post(f"/v1/jobs/{j}/cancel", headers=alice).status_code == 200


def test_requests_without_a_live_key_get_401_and_change_nothing(
    secured: TestClient, make_key: Callable[[str], str], database_url: str
) -> None:
    token = make_key("carol")
    before = _counts(database_url)
    forged = token[:-4] + ("AAAA" if not token.endswith("AAAA") else "BBBB")
    unknown = bearer("pgs_0000000000000000_" + "x" * 43)
    for headers in [{}, {"Authorization": "Basic Zm9vOmJhcg=="}, {"Authorization": "Bearer "},
                    unknown, bearer(forged), bearer("not-a-key")]:  # fmt: skip
        r = secured.post("/v1/policies", json={"template": "hello_world"}, headers=headers)
        assert r.status_code == 401, headers
        assert r.headers["content-type"] == "application/problem+json"
        assert r.headers["WWW-Authenticate"] == "Bearer"
        assert r.json()["status"] == 401 and r.json()["detail"]
    assert _counts(database_url) == before
    # Health, readiness, metrics and the docs stay open.
    for path in ("/healthz", "/readyz", "/metrics", "/docs", "/openapi.json"):
        assert secured.get(path).status_code == 200, path


def test_behind_a_root_path_the_v1_routes_still_need_a_key(
    database_url: str, make_key: Callable[[str], str]
) -> None:
    """`uvicorn --root-path /api` or a proxy prefix: the router matches `/v1/...` after `/api`."""
    settings = Settings(database_url=database_url, auth="required")
    token = make_key("dave")
    with TestClient(create_app(settings), root_path="/api") as prefixed:
        before = _counts(database_url)
        assert prefixed.get("/api/v1/policies").status_code == 401
        r = prefixed.post("/api/v1/policies", json={"template": "hello_world"})
        assert r.status_code == 401 and r.headers["content-type"] == "application/problem+json"
        assert _counts(database_url) == before
        assert prefixed.get("/api/v1/policies", headers=bearer(token)).status_code == 200


def test_a_route_reached_without_the_middleware_is_refused_not_anonymous(secured: TestClient) -> None:
    """Fail closed: were a /v1 route ever reached past the middleware, no caller means 401."""
    request = Request({"type": "http", "app": secured.app, "headers": [], "state": {}})
    with pytest.raises(Unauthorized):
        caller_of(request)


def test_openapi_declares_the_bearer_scheme_on_every_v1_operation(secured: TestClient) -> None:
    schema = secured.get("/openapi.json").json()
    assert schema["components"]["securitySchemes"]["apiKey"] == {
        "type": "http",
        "scheme": "bearer",
        "description": "An API key from `pgs keys create NAME`: required on this server.",
    }
    for path, operations in schema["paths"].items():
        for operation in operations.values():
            if path.startswith("/v1/"):
                assert operation["security"] == [{"apiKey": []}], path
                assert "401" in operation["responses"], path
            else:
                assert "security" not in operation, path


def test_without_authentication_one_user_owns_everything(client_without_auth: TestClient) -> None:
    created = client_without_auth.post("/v1/policies", json={"template": "hello_world"})
    assert created.status_code == 201
    # A bearer header is ignored when authentication is disabled: nothing is hidden.
    r = client_without_auth.get("/v1/policies", headers=bearer("pgs_0000000000000000_" + "x" * 43))
    assert r.json()["total"] == 1
