"""`pgs keys`: a key is printed once and stored only as a hash; revoking refuses it at once."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from collections.abc import Callable

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from service.auth.keys import KEY_PATTERN
from service.cli import is_loopback
from tests.auth.conftest import bearer
from tests.conftest import Server


def pgs(database_url: str, *args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *args],
        env={**os.environ, "PGS_DATABASE_URL": database_url, **(env or {})},
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.slow
def test_create_prints_the_key_once_and_stores_only_its_hash(database_url: str) -> None:
    made = pgs(database_url, "keys", "create", "ci robot")
    assert made.returncode == 0, made.stderr
    token = made.stdout.strip()
    match = KEY_PATTERN.match(token)
    assert match is not None and "only time it is shown" in made.stderr
    assert "Ocp-Apim-Subscription-Key: <key>" in made.stderr  # how the Personalizer API takes it
    key_id, secret = match.groups()
    engine = create_engine(database_url)
    with engine.connect() as conn:
        rows = conn.execute(text("SELECT id, name, secret_sha256 FROM api_keys")).all()
    engine.dispose()
    assert [tuple(r) for r in rows] == [(key_id, "ci robot", hashlib.sha256(secret.encode()).hexdigest())]
    listed = pgs(database_url, "keys", "list")
    assert f"pgs_{key_id}" in listed.stdout and "ci robot" in listed.stdout
    assert secret not in listed.stdout  # the secret is never shown again


@pytest.mark.slow
def test_revoke_by_id_or_name_and_unknown_keys(database_url: str) -> None:
    first = pgs(database_url, "keys", "create", "alpha").stdout.strip()
    pgs(database_url, "keys", "create", "beta")
    key_id = first.split("_")[1]
    assert pgs(database_url, "keys", "revoke", f"pgs_{key_id}").returncode == 0
    assert pgs(database_url, "keys", "revoke", "beta").returncode == 0
    unknown = pgs(database_url, "keys", "revoke", "gamma")
    assert unknown.returncode == 1 and "no API key 'gamma'" in unknown.stderr
    listed = pgs(database_url, "keys", "list").stdout.splitlines()[1:]
    assert len(listed) == 2 and all(not line.rstrip().endswith(" -") for line in listed)


@pytest.mark.slow
def test_a_revoked_key_is_refused_at_once_by_a_running_server(database_url: str) -> None:
    token = pgs(database_url, "keys", "create", "temp").stdout.strip()
    server = Server(database_url, env={"PGS_AUTH": "required"}, args=["--workers", "0"]).start()
    try:
        with httpx.Client(base_url=server.url, headers=bearer(token), timeout=10) as client:
            assert client.get("/v1/policies").status_code == 200
            job = client.post("/v1/jobs", json={"environment": "puck_world", "epochs": 10}).json()
            # With no worker the job stays queued, so its event stream stays open until told otherwise.
            with client.stream("GET", f"/v1/jobs/{job['id']}/events") as events:
                lines = events.iter_lines()
                assert next(lines) == "event: progress"
                assert pgs(database_url, "keys", "revoke", "temp").returncode == 0
                r = client.get("/v1/policies")
                assert r.status_code == 401 and "revoked" in r.json()["detail"]
                rest = list(lines)  # the open stream ends too, within a poll
            assert "event: unauthorized" in rest
            problem = json.loads(rest[rest.index("event: unauthorized") + 1].removeprefix("data: "))
            assert problem["status"] == 401 and "revoked" in problem["detail"]
    finally:
        server.stop()


@pytest.mark.slow
def test_serve_refuses_a_public_address_without_authentication(database_url: str) -> None:
    refused = pgs(database_url, "serve", "--host", "0.0.0.0", "--workers", "0", env={"PGS_AUTH": "disabled"})
    assert refused.returncode != 0
    assert "refusing to listen on 0.0.0.0" in refused.stderr and "--insecure-bind" in refused.stderr
    assert all(is_loopback(h) for h in ("127.0.0.1", "::1", "localhost", "127.0.0.2"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "::", "10.1.2.3", "example.org"))


def test_too_many_active_jobs_get_429_with_retry_after_per_key(
    secured: TestClient, make_key: Callable[[str], str], database_url: str
) -> None:
    alice, bob = bearer(make_key("alice")), bearer(make_key("bob"))
    body = {"environment": "hello_world", "epochs": 5}
    for _ in range(3):  # the fixture's limit
        assert secured.post("/v1/jobs", json=body, headers=alice).status_code == 202
    r = secured.post("/v1/jobs", json=body, headers=alice)
    assert r.status_code == 429 and r.headers["content-type"] == "application/problem+json"
    assert 1 <= int(r.headers["Retry-After"]) <= 3600
    assert "limit is 3" in r.json()["detail"]
    assert secured.get("/v1/jobs", headers=alice).json()["total"] == 3
    assert secured.get("/v1/policies", headers=alice).json()["total"] == 3  # no policy made for it
    # Another key has its own allowance; an ended job frees a place.
    assert secured.post("/v1/jobs", json=body, headers=bob).status_code == 202
    first = secured.get("/v1/jobs", headers=alice).json()["items"][0]["id"]
    assert secured.post(f"/v1/jobs/{first}/cancel", headers=alice).status_code == 200
    assert secured.post("/v1/jobs", json=body, headers=alice).status_code == 202
