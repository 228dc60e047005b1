"""Concurrent rewards against a real uvicorn server: none lost, none applied twice."""

from __future__ import annotations

import math
import threading
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from tests.conftest import Server

pytestmark = pytest.mark.slow  # a real server and thousands of requests


def test_8_threads_send_2000_rewards_to_one_policy_and_all_apply(server: Server) -> None:
    with httpx.Client(base_url=server.url, timeout=60) as c:
        p = c.post("/v1/policies", json={"template": "hello_world", "init": {"seed": 3}}).json()
        ids = [
            c.post(f"/v1/policies/{p['id']}/decisions", json={"state": [1]}).json()["id"] for _ in range(2000)
        ]

    def send(chunk: list[str]) -> list[int]:
        with httpx.Client(base_url=server.url, timeout=60) as c:
            return [
                c.post(f"/v1/decisions/{d}/reward", json={"reward": 1.0 if i % 2 else -1.0}).status_code
                for i, d in enumerate(chunk)
            ]

    with ThreadPoolExecutor(8) as pool:
        statuses = [s for chunk in pool.map(send, [ids[i::8] for i in range(8)]) for s in chunk]
    assert statuses.count(200) == 2000
    with httpx.Client(base_url=server.url, timeout=60) as c:
        assert c.get(f"/v1/policies/{p['id']}").json()["version"] == 2000
        assert c.get(f"/v1/policies/{p['id']}/rewards", params={"window": 2000}).json()["count"] == 2000
        theta = c.get(f"/v1/policies/{p['id']}/theta").json()["theta"]
        assert all(math.isfinite(v) for row in theta for v in row)
        # every decision took its reward exactly once: a second one is refused for each
        assert all(
            c.post(f"/v1/decisions/{d}/reward", json={"reward": 1}).status_code == 409 for d in ids[:50]
        )


def test_two_simultaneous_rewards_for_one_decision_one_wins(server: Server) -> None:
    with httpx.Client(base_url=server.url, timeout=30) as c:
        p = c.post("/v1/policies", json={"template": "hello_world"}).json()
        decisions = [
            c.post(f"/v1/policies/{p['id']}/decisions", json={"state": [1]}).json()["id"] for _ in range(20)
        ]
    for d in decisions:
        barrier = threading.Barrier(2)

        def race(decision: str = d, barrier: threading.Barrier = barrier) -> int:
            with httpx.Client(base_url=server.url, timeout=30) as c:
                barrier.wait()
                return c.post(f"/v1/decisions/{decision}/reward", json={"reward": 1}).status_code

        with ThreadPoolExecutor(2) as pool:
            results = sorted(pool.map(lambda _: race(), range(2)))
        assert results == [200, 409]
    with httpx.Client(base_url=server.url, timeout=30) as c:
        assert c.get(f"/v1/policies/{p['id']}").json()["version"] == 20
