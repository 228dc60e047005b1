"""Retries, by a transport that answers what each test scripts: which failures are tried again, how
long the client waits, and that a logical call keeps one Idempotency-Key across its tries while
each new call gets a new one. The same for `AsyncClient`."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

import httpx
import pytest

from pgs_client import (
    AsyncClient,
    Client,
    Conflict,
    ConnectionFailed,
    InsufficientStorage,
    InternalServerError,
    Retry,
    TooManyRequests,
    Unavailable,
)

FAST = Retry(attempts=4, backoff=0.001, max_backoff=0.5)
DECISION = {
    "id": "d1", "policy_id": "p1", "policy_version": 0, "recorded": True, "probability": 0.5,
    "heads": [{"name": "action", "index": 0, "label": "a", "probabilities": [0.5, 0.5]}],
}  # fmt: skip
Step = Callable[[httpx.Request], httpx.Response]


def problem(status: int, slug: str, headers: dict[str, str] | None = None) -> httpx.Response:
    body = {"type": f"/problems/{slug}", "title": slug, "status": status, "detail": f"{slug} happened"}
    return httpx.Response(
        status, json=body, headers={"content-type": "application/problem+json", **(headers or {})}
    )


def drop(request: httpx.Request) -> httpx.Response:
    raise httpx.RemoteProtocolError("Server disconnected without sending a response.", request=request)


def ok(_request: httpx.Request) -> httpx.Response:
    return httpx.Response(201, json=DECISION)


class Script:
    """Answers the n-th request with the n-th step (the last one repeats), and keeps the requests."""

    def __init__(self, *steps: Step) -> None:
        self.steps = list(steps)
        self.requests: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        return self.steps[min(len(self.requests), len(self.steps)) - 1](request)

    def keys(self) -> list[str | None]:
        return [r.headers.get("idempotency-key") for r in self.requests]


def client(script: Script, retry: Retry = FAST) -> Client:
    return Client("http://pgs.test", retry=retry, transport=httpx.MockTransport(script))


def test_a_dropped_connection_is_tried_again_with_the_same_idempotency_key() -> None:
    script = Script(drop, drop, ok)
    decision = client(script).create_decision("p1", {"state": [1.0]})
    assert decision.id == "d1"
    keys = script.keys()
    assert len(keys) == 3 and keys[0] is not None and len(set(keys)) == 1
    assert [r.content for r in script.requests] == [b'{"state":[1.0]}'] * 3


def test_each_logical_call_gets_a_new_key_and_a_given_key_is_used_as_is() -> None:
    script = Script(ok)
    pgs = client(script)
    pgs.create_decision("p1", {"state": [1.0]})
    pgs.create_decision("p1", {"state": [1.0]})
    pgs.create_decision("p1", {"state": [1.0]}, idempotency_key="my-step-17")
    first, second, given = script.keys()
    assert first != second and given == "my-step-17"


def test_reads_carry_no_idempotency_key_and_are_tried_again_too() -> None:
    policy = {"items": [], "total": 0, "limit": 20, "offset": 0}
    script = Script(drop, lambda _r: httpx.Response(200, json=policy))
    assert client(script).list_policies().total == 0
    assert script.keys() == [None, None]


def test_503_waits_for_retry_after_then_succeeds() -> None:
    script = Script(lambda _r: problem(503, "unavailable", {"Retry-After": "0.2"}), ok)
    start = time.monotonic()
    client(script).create_decision("p1", {"state": [1.0]})
    assert time.monotonic() - start >= 0.2
    assert len(script.requests) == 2 and len(set(script.keys())) == 1


def test_a_409_with_retry_after_is_a_first_try_still_in_flight_and_is_waited_for() -> None:
    script = Script(lambda _r: problem(409, "conflict", {"Retry-After": "0"}), ok)
    assert client(script).create_decision("p1", {"state": [1.0]}).id == "d1"
    assert len(script.requests) == 2 and len(set(script.keys())) == 1


def test_a_retry_after_longer_than_the_longest_wait_is_raised_with_it() -> None:
    script = Script(lambda _r: problem(429, "too-many-requests", {"Retry-After": "30"}))
    with pytest.raises(TooManyRequests) as caught:
        client(script).create_job({"environment": "hello_world", "epochs": 1})
    assert caught.value.retry_after == 30 and len(script.requests) == 1


@pytest.mark.parametrize(
    ("answer", "error"),
    [
        (lambda _r: problem(500, "internal-server-error"), InternalServerError),
        (lambda _r: problem(507, "insufficient-storage"), InsufficientStorage),
        (lambda _r: problem(409, "conflict"), Conflict),
    ],
)
def test_errors_that_a_retry_cannot_cure_are_raised_after_one_try(
    answer: Step, error: type[Exception]
) -> None:
    script = Script(answer)
    with pytest.raises(error):
        client(script).reward_decision("d1", {"reward": 1.0})
    assert len(script.requests) == 1


def test_after_the_last_attempt_the_last_failure_is_raised() -> None:
    script = Script(drop)
    with pytest.raises(ConnectionFailed, match="no answer") as caught:
        client(script).create_decision("p1", {"state": [1.0]})
    assert isinstance(caught.value.__cause__, httpx.RemoteProtocolError)
    assert len(script.requests) == FAST.attempts
    script = Script(lambda _r: problem(503, "unavailable"))
    with pytest.raises(Unavailable):
        client(script).create_decision("p1", {"state": [1.0]})
    assert len(script.requests) == FAST.attempts


def test_waits_double_up_to_the_cap_and_keep_a_random_half() -> None:
    retry = Retry(attempts=10, backoff=0.1, max_backoff=0.5)
    error = httpx.ConnectError("refused")
    for attempt, full in [(1, 0.1), (2, 0.2), (3, 0.4), (4, 0.5), (9, 0.5)]:
        waits = [retry.wait_after_error(attempt, error) for _ in range(200)]
        assert all(w is not None and full / 2 <= w <= full for w in waits), attempt
        assert max(w for w in waits if w is not None) - min(w for w in waits if w is not None) > full / 4
    assert retry.wait_after_error(10, error) is None
    assert retry.wait_after_error(1, httpx.UnsupportedProtocol("ftp://")) is None  # our mistake


def test_readiness_is_asked_once() -> None:
    script = Script(lambda _r: problem(503, "unavailable"))
    with pytest.raises(Unavailable):
        client(script).readyz()
    assert len(script.requests) == 1


def test_retry_attempts_one_tries_once() -> None:
    script = Script(drop, ok)
    with pytest.raises(ConnectionFailed):
        client(script, Retry(attempts=1)).create_decision("p1", {"state": [1.0]})
    assert len(script.requests) == 1


def test_the_async_client_retries_with_one_key_per_call() -> None:
    script = Script(drop, lambda _r: problem(503, "unavailable", {"Retry-After": "0"}), ok)

    async def run() -> list[str]:
        async with AsyncClient("http://pgs.test", retry=FAST, transport=httpx.MockTransport(script)) as pgs:
            first = await pgs.create_decision("p1", {"state": [1.0]})
            second = await pgs.create_decision("p1", {"state": [1.0]})
            return [str(first.id), str(second.id)]

    assert asyncio.run(run()) == ["d1", "d1"]
    keys = script.keys()
    assert len(keys) == 4 and keys[0] == keys[1] == keys[2] != keys[3]


def test_the_api_key_is_sent_as_a_bearer_token(monkeypatch: pytest.MonkeyPatch) -> None:
    script = Script(ok)
    Client("http://pgs.test", api_key="pgs_a_b", transport=httpx.MockTransport(script)).create_decision(
        "p1", {"state": [1.0]}
    )
    monkeypatch.setenv("PGS_API_KEY", "pgs_from_env")
    monkeypatch.setenv("PGS_URL", "http://elsewhere.test/")
    Client(transport=httpx.MockTransport(script)).create_decision("p1", {"state": [1.0]})
    assert [r.headers["authorization"] for r in script.requests] == ["Bearer pgs_a_b", "Bearer pgs_from_env"]
    assert str(script.requests[1].url) == "http://elsewhere.test/v1/policies/p1/decisions"
