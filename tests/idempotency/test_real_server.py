"""Idempotent retries against a real `pgs serve`: a request whose connection was cut, then retried.

Retries racing a first attempt in flight: tests/idempotency/test_race.py (held on an event)."""

from __future__ import annotations

import json
import socket

import httpx
import pytest
from sqlalchemy import create_engine, text

from tests.conftest import Server
from tests.waiting import wait_until

pytestmark = pytest.mark.slow


def _send_and_hang_up(server: Server, path: str, body: bytes, key: str) -> None:
    """The whole request on a raw socket, then the connection closed before any answer is read."""
    request = (
        f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\nContent-Type: application/json\r\n"
        f"Idempotency-Key: {key}\r\nContent-Length: {len(body)}\r\n\r\n"
    ).encode() + body
    with socket.create_connection(("127.0.0.1", server.port)) as sock:
        sock.sendall(request)
        sock.shutdown(socket.SHUT_WR)
    # closed here: the client never reads the answer


def _wait_for_claim(database_url: str, key: str) -> None:
    """Until the server has claimed `key` (its request was read and is running, or has run)."""
    engine = create_engine(database_url)

    def claimed() -> bool:
        with engine.connect() as conn:
            return (
                conn.execute(text("SELECT 1 FROM idempotency_keys WHERE key = :k"), {"k": key}).first()
                is not None
            )

    try:
        wait_until(claimed, f"the server claimed Idempotency-Key {key!r}", interval=0.01)
    finally:
        engine.dispose()


def _decision(server: Server, policy: str) -> str:
    answer = httpx.post(f"{server.url}/v1/policies/{policy}/decisions", json={"state": [1]})
    decision: str = answer.json()["id"]
    return decision


def test_a_reward_whose_connection_was_cut_is_applied_once_when_retried(server: Server) -> None:
    policy = httpx.post(f"{server.url}/v1/policies", json={"template": "hello_world"}).json()["id"]
    decision = _decision(server, policy)
    body = json.dumps({"reward": 1.0}).encode()
    _send_and_hang_up(server, f"/v1/decisions/{decision}/reward", body, "cut-reward")
    retried = httpx.post(
        f"{server.url}/v1/decisions/{decision}/reward", content=body,
        headers={"content-type": "application/json", "Idempotency-Key": "cut-reward"}, timeout=30,
    )  # fmt: skip
    assert retried.status_code == 200, retried.text
    assert retried.json()["policy_version"] == 1
    state = httpx.get(f"{server.url}/v1/policies/{policy}").json()
    history = httpx.get(f"{server.url}/v1/policies/{policy}/rewards").json()
    assert state["version"] == 1 and history["count"] == 1  # one update, one reward


def test_a_batch_whose_connection_was_cut_is_recorded_once_when_retried(server: Server) -> None:
    policy = httpx.post(f"{server.url}/v1/policies", json={"template": "hello_world"}).json()["id"]
    path = f"/v1/policies/{policy}/decisions/batch"
    body = json.dumps({"states": [[1.0]] * 1024}).encode()
    _send_and_hang_up(server, path, body, "cut-batch")
    _wait_for_claim(server.database_url, "cut-batch")  # the cut request was read: the retry races it
    retried = httpx.post(
        server.url + path, content=body,
        headers={"content-type": "application/json", "Idempotency-Key": "cut-batch"}, timeout=30,
    )  # fmt: skip
    assert retried.status_code == 201, retried.text
    assert len(retried.json()["decisions"]) == 1024
    history = httpx.get(f"{server.url}/v1/policies/{policy}/rewards").json()
    assert history["decisions"] == 1024  # the first attempt's and the retry's are one
