"""Retries racing the first attempt of a keyed reward: they wait for it and replay its answer.

The first attempt is held on an event (its write does not start until the test says so), so the
race is the same on every run and on any machine: the retries are all seen in flight first.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextvars import ContextVar
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from starlette.types import ASGIApp, Receive, Scope, Send

from service.app import create_app
from service.config import Settings
from service.idempotency import store
from service.idempotency.fence import current_fence
from service.policies.writes import Reward
from service.writes.writer import Writer

KEY = "Idempotency-Key"
ATTEMPT = "x-test-attempt"  # the test's number for each request; the service ignores the header
EVENT = 60.0  # a fail-safe for a wait on an event that should come at once: a hung test fails, not hangs

attempt: ContextVar[int] = ContextVar("attempt", default=-1)


class Numbered:
    """The app, with each request's ATTEMPT header in `attempt` (seen by the middleware's threads too)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            attempt.set(int(dict(scope["headers"]).get(ATTEMPT.encode(), b"-1")))
        await self.app(scope, receive, send)


class FirstAttemptHeld:
    """Holds the first keyed reward before its write until `release`; records which attempts the
    key's store told to wait (InFlight), and what each claim answered."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.writing, self.release = threading.Event(), threading.Event()
        self.in_flight: set[int] = set()
        self.changed = threading.Condition()
        claim, submit = store.claim, Writer.submit

        def observed_claim(*args: Any, **kwargs: Any) -> store.Claim:
            claimed = claim(*args, **kwargs)
            if isinstance(claimed, store.InFlight):
                with self.changed:
                    self.in_flight.add(attempt.get())
                    self.changed.notify_all()
            return claimed

        async def held_submit(writer: Writer, op: Any) -> Any:
            if isinstance(op, Reward) and current_fence.get() is not None and attempt.get() == 0:
                self.writing.set()
                await asyncio.to_thread(self.release.wait, EVENT)
            return await submit(writer, op)

        monkeypatch.setattr(store, "claim", observed_claim)
        monkeypatch.setattr(Writer, "submit", held_submit)

    def wait_in_flight(self, attempts: set[int]) -> None:
        with self.changed:
            assert self.changed.wait_for(lambda: attempts <= self.in_flight, EVENT), self.in_flight


@pytest.fixture
def held(monkeypatch: pytest.MonkeyPatch) -> FirstAttemptHeld:
    return FirstAttemptHeld(monkeypatch)


def _client(database_url: str, **settings: Any) -> TestClient:
    return TestClient(Numbered(create_app(Settings(database_url=database_url, **settings))))


@pytest.fixture
def client(database_url: str) -> Iterator[TestClient]:
    with _client(database_url) as c:
        yield c


def _decision(client: TestClient) -> tuple[str, str]:
    policy = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
    decision = client.post(f"/v1/policies/{policy}/decisions", json={"state": [1]}).json()["id"]
    return policy, decision


def _reward(client: TestClient, decision: str, number: int) -> httpx.Response:
    return client.post(
        f"/v1/decisions/{decision}/reward", json={"reward": 0.5}, headers={KEY: "race", ATTEMPT: str(number)}
    )


def test_seven_retries_racing_the_first_attempt_wait_for_it_and_replay_its_answer(
    client: TestClient, held: FirstAttemptHeld
) -> None:
    policy, decision = _decision(client)
    with ThreadPoolExecutor(8) as pool:
        first = pool.submit(_reward, client, decision, 0)
        assert held.writing.wait(EVENT)  # the first attempt holds the key, its write not started
        retries = [pool.submit(_reward, client, decision, n) for n in range(1, 8)]
        held.wait_in_flight(set(range(1, 8)))  # every retry was told the key is in flight...
        assert not any(r.done() for r in retries)  # ...and waits, none answered yet
        held.release.set()
        answers = [first.result(EVENT), *(r.result(EVENT) for r in retries)]
    assert [a.status_code for a in answers] == [200] * 8
    assert len({a.content for a in answers}) == 1  # every one the first attempt's answer
    assert "idempotent-replayed" not in answers[0].headers
    assert all(a.headers["idempotent-replayed"] == "true" for a in answers[1:])
    assert client.get(f"/v1/policies/{policy}").json()["version"] == 1
    assert client.get(f"/v1/policies/{policy}/rewards").json()["count"] == 1


@pytest.mark.slow
def test_a_live_first_attempt_that_outlasts_its_hold_is_not_taken_over(
    database_url: str, held: FirstAttemptHeld
) -> None:
    """The first attempt renews its hold while it runs: a retry waits its whole wait and gets 409 (the
    first is still in flight), rather than taking the key over and applying the reward itself."""
    with _client(database_url, idempotency_wait_seconds=3) as client:
        policy, decision = _decision(client)
        with ThreadPoolExecutor(2) as pool:
            first = pool.submit(_reward, client, decision, 0)
            assert held.writing.wait(EVENT)
            late = _reward(client, decision, 1)  # answered once its wait (3 s) is over
            assert late.status_code == 409 and "still in flight" in late.json()["detail"], late.text
            assert client.get(f"/v1/policies/{policy}").json()["version"] == 0  # nothing applied
            held.release.set()
            assert first.result(EVENT).status_code == 200
        again = _reward(client, decision, 2)
        assert again.status_code == 200 and again.headers["idempotent-replayed"] == "true"
        assert again.content == first.result().content
        assert client.get(f"/v1/policies/{policy}").json()["version"] == 1
