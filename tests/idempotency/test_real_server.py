"""Idempotent retries against a real `pgs serve`: a cut connection, and retries racing each other."""

from __future__ import annotations

import json
import socket
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from tests.conftest import Server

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
    time.sleep(0.05)  # let the cut request be read (and, most often, committed) before the retry
    retried = httpx.post(
        server.url + path, content=body,
        headers={"content-type": "application/json", "Idempotency-Key": "cut-batch"}, timeout=30,
    )  # fmt: skip
    assert retried.status_code == 201, retried.text
    assert len(retried.json()["decisions"]) == 1024
    history = httpx.get(f"{server.url}/v1/policies/{policy}/rewards").json()
    assert history["decisions"] == 1024  # the first attempt's and the retry's are one


def test_eight_concurrent_retries_of_one_keyed_reward_apply_it_once_and_agree(server: Server) -> None:
    policy = httpx.post(f"{server.url}/v1/policies", json={"template": "hello_world"}).json()["id"]
    decision = _decision(server, policy)

    def retry(_: int) -> httpx.Response:
        return httpx.post(
            f"{server.url}/v1/decisions/{decision}/reward", json={"reward": 0.5},
            headers={"Idempotency-Key": "eight-threads"}, timeout=30,
        )  # fmt: skip

    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(retry, range(8)))
    assert [a.status_code for a in answers] == [200] * 8
    assert len({a.content for a in answers}) == 1  # every one the same answer
    assert sum(a.headers.get("idempotent-replayed") == "true" for a in answers) == 7  # one ran
    assert httpx.get(f"{server.url}/v1/policies/{policy}").json()["version"] == 1
    assert httpx.get(f"{server.url}/v1/policies/{policy}/rewards").json()["count"] == 1
