"""With PGS_AUTH=required, another key's episodes are not found (404) and nothing of them changes."""

from __future__ import annotations

from collections.abc import Callable

from fastapi.testclient import TestClient

from tests.auth.conftest import bearer
from tests.policies.conftest import snapshot


def test_another_key_sees_no_episode_and_changes_nothing(
    secured: TestClient, make_key: Callable[[str], str], database_url: str
) -> None:
    alice, bob = bearer(make_key("alice")), bearer(make_key("bob"))
    body = {"name": "p", "features": 2, "heads": [{"name": "h", "actions": ["a", "b"]}]}
    policy = secured.post("/v1/policies", json=body, headers=alice).json()["id"]
    mine = secured.post("/v1/policies", json=body, headers=bob).json()["id"]
    episode = secured.post(f"/v1/policies/{policy}/episodes", json={}, headers=alice).json()["id"]
    decision = secured.post(
        f"/v1/policies/{policy}/decisions", json={"state": [1, 2], "episode_id": episode}, headers=alice
    ).json()["id"]
    before = snapshot(database_url)
    for method, url, payload in [
        ("POST", f"/v1/policies/{policy}/episodes", {}),
        ("GET", f"/v1/episodes/{episode}", None),
        ("POST", f"/v1/episodes/{episode}/end", {"rewards": [1.0]}),
        ("POST", f"/v1/policies/{mine}/decisions", {"state": [1, 2], "episode_id": episode}),
        ("POST", f"/v1/decisions/{decision}/reward", {"reward": 1.0}),
    ]:
        r = secured.request(method, url, json=payload, headers=bob)
        assert r.status_code == 404, (method, url, r.text)
    assert snapshot(database_url) == before
    assert secured.get(f"/v1/episodes/{episode}", headers=alice).json()["steps"] == 1
    assert (
        secured.post(f"/v1/episodes/{episode}/end", json={"rewards": [1.0]}, headers=alice).status_code == 200
    )
