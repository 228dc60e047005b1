"""Idempotency-Key: a retry gets the first answer again, and nothing is applied twice."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from datetime import timedelta
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, func, select, text, update

from service.api.idempotency import fingerprint
from service.app import create_app
from service.auth.keys import create_key
from service.chores.runner import run
from service.chores.schedule import worker_chores
from service.config import Settings
from service.db import make_engine, make_sessionmaker, transaction, utcnow
from service.errors import Conflict
from service.idempotency import store
from service.idempotency.fence import current_fence
from service.idempotency.models import IdempotencyKey
from service.policies.writes import Decide
from service.writes.writer import Writer
from tests.policies.conftest import snapshot as every_row


def snapshot(database_url: str) -> dict[str, Any]:
    """Every row, but the workers' presence (a worker of an earlier test's server may still beat)."""
    return {table: rows for table, rows in every_row(database_url).items() if table != "workers"}


KEY = "Idempotency-Key"
CRASHED = {KEY: "crash", "content-type": "application/json"}  # the key of the attempts made to stop


def _policy(client: TestClient) -> str:
    policy: str = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
    return policy


def _decision(client: TestClient, policy: str, **extra: Any) -> str:
    decision: str = client.post(f"/v1/policies/{policy}/decisions", json={"state": [1], **extra}).json()["id"]
    return decision


# Each: (the request's path and body, given a fresh policy and client) for every kind of POST.
WRITES: dict[str, Callable[[TestClient, str], tuple[str, dict[str, Any]]]] = {
    "create a policy": lambda c, p: ("/v1/policies", {"template": "puck_world"}),
    "a decision": lambda c, p: (f"/v1/policies/{p}/decisions", {"state": [1]}),
    "a batch of decisions": lambda c, p: (f"/v1/policies/{p}/decisions/batch", {"states": [[1]] * 7}),
    "a reward": lambda c, p: (f"/v1/decisions/{_decision(c, p)}/reward", {"reward": 1.0}),
    "a trajectory's rewards": lambda c, p: (
        f"/v1/policies/{p}/rewards",
        {"rewards": [{"decision_id": _decision(c, p), "reward": r} for r in (1.0, -1.0)]},
    ),
    "an activation": lambda c, p: (f"/v1/decisions/{_decision(c, p, activate=False)}/activate", {}),
    "a job": lambda c, p: ("/v1/jobs", {"environment": "hello_world", "epochs": 5, "seed": 1}),
    "a refused reward (409)": lambda c, p: (f"/v1/decisions/{_rewarded(c, p)}/reward", {"reward": 1.0}),
}


def _rewarded(client: TestClient, policy: str) -> str:
    decision = _decision(client, policy)
    assert client.post(f"/v1/decisions/{decision}/reward", json={"reward": 1.0}).status_code == 200
    return decision


@pytest.mark.parametrize("write", list(WRITES))
def test_a_retry_gets_the_first_answer_again_and_changes_nothing(
    write: str, client: TestClient, database_url: str
) -> None:
    path, body = WRITES[write](client, _policy(client))
    first = client.post(path, json=body, headers={KEY: "retry-1"})
    assert first.status_code < 500 and "idempotent-replayed" not in first.headers
    after_first = snapshot(database_url)
    for _ in range(2):
        again = client.post(path, json=body, headers={KEY: "retry-1"})
        assert (again.status_code, again.content) == (first.status_code, first.content)
        assert again.headers["idempotent-replayed"] == "true"
        assert again.headers["content-type"] == first.headers["content-type"]
        assert again.headers.get("location") == first.headers.get("location")
    assert snapshot(database_url) == after_first  # nothing applied twice, nothing else written


def test_the_same_key_with_another_body_or_route_is_422_and_runs_nothing(
    client: TestClient, database_url: str
) -> None:
    policy = _policy(client)
    assert (
        client.post(f"/v1/policies/{policy}/decisions", json={"state": [1]}, headers={KEY: "k"}).status_code
        == 201
    )
    before = snapshot(database_url)
    others = [
        (f"/v1/policies/{policy}/decisions", {"state": [2]}),
        (f"/v1/policies/{policy}/decisions/batch", {"states": [[1]]}),
        ("/v1/policies", {}),
    ]
    for path, body in others:
        answer = client.post(path, json=body, headers={KEY: "k"})
        assert answer.status_code == 422 and answer.headers["content-type"] == "application/problem+json"
        assert answer.json()["errors"][0]["type"] == "idempotency_key_reused"
        assert f"/v1/policies/{policy}/decisions" in answer.json()["detail"]
    assert snapshot(database_url) == before


def test_the_same_json_value_in_other_words_is_the_same_request(client: TestClient) -> None:
    policy = _policy(client)
    url = f"/v1/policies/{policy}/decisions"
    json_type = {"content-type": "application/json", KEY: "spaces"}
    first = client.post(url, content=b'{"state": [1.0], "mode": "sample"}', headers=json_type)
    again = client.post(url, content=b'{ "mode" : "sample",\n "state" : [1.0] }', headers=json_type)
    assert again.headers["idempotent-replayed"] == "true" and again.json() == first.json()


@pytest.mark.parametrize(
    "header",
    [[(KEY, "")], [(KEY, "   ")], [(KEY, "x" * 256)], [(KEY.encode(), b"caf\xc3\xa9")], [(KEY, "a\tb")],
     [(KEY, "one"), (KEY, "two")]],
    ids=["empty", "blank", "too long", "not ASCII", "a control character", "twice"],
)  # fmt: skip
def test_a_bad_idempotency_key_header_is_400_and_runs_nothing(
    header: list[tuple[Any, Any]], client: TestClient, database_url: str
) -> None:
    policy = _policy(client)
    before = snapshot(database_url)
    answer = client.post(f"/v1/policies/{policy}/decisions", json={"state": [1]}, headers=header)
    assert answer.status_code == 400 and answer.headers["content-type"] == "application/problem+json"
    assert answer.json()["errors"][0]["loc"] == ["header", "Idempotency-Key"]
    assert snapshot(database_url) == before


def test_a_key_of_255_printable_characters_is_accepted(client: TestClient) -> None:
    key = "".join(chr(32 + i % 95) for i in range(255)).strip() + "~"
    answer = client.post(
        f"/v1/policies/{_policy(client)}/decisions", json={"state": [1]}, headers={KEY: key[-255:]}
    )
    assert answer.status_code == 201


def test_the_keys_of_different_callers_are_independent(database_url: str) -> None:
    engine = make_engine(database_url)
    with transaction(make_sessionmaker(engine)) as session:
        tokens = [create_key(session, name).token for name in ("alice", "bob")]
    engine.dispose()
    with TestClient(create_app(Settings(database_url=database_url, auth="required"))) as client:
        made = {}
        for token in tokens:
            auth = {"Authorization": f"Bearer {token}", KEY: "shared-key"}
            made[token] = client.post("/v1/policies", json={"template": "hello_world"}, headers=auth)
            assert made[token].status_code == 201 and "idempotent-replayed" not in made[token].headers
        assert made[tokens[0]].json()["id"] != made[tokens[1]].json()["id"]
        for token in tokens:  # each replays its own; another body is 422 for each alone
            auth = {"Authorization": f"Bearer {token}", KEY: "shared-key"}
            again = client.post("/v1/policies", json={"template": "hello_world"}, headers=auth)
            assert again.json() == made[token].json() and again.headers["idempotent-replayed"] == "true"
        for token in tokens:
            listed = client.get("/v1/policies", headers={"Authorization": f"Bearer {token}"}).json()
            assert listed["total"] == 1


def test_an_expired_key_is_new_again_and_the_workers_prune_it(client: TestClient, database_url: str) -> None:
    policy = _policy(client)
    url = f"/v1/policies/{policy}/decisions"
    assert client.post(url, json={"state": [1]}, headers={KEY: "old"}).status_code == 201
    assert client.post(url, json={"state": [2]}, headers={KEY: "old"}).status_code == 422  # kept
    assert client.post(url, json={"state": [1]}, headers={KEY: "other"}).status_code == 201
    engine = make_engine(database_url)
    _expire(engine, "old")  # its PGS_IDEMPOTENCY_TTL_HOURS are over (moved, rather than waited for)
    reused = client.post(url, json={"state": [2]}, headers={KEY: "old"})
    assert reused.status_code == 201 and "idempotent-replayed" not in reused.headers
    settings = Settings(database_url=database_url)
    pruning = {chore.name: chore for chore in worker_chores(settings)}["idempotency_keys"]
    assert run(engine, pruning) == 0  # nothing is past its time now
    _expire(engine, "old", "other")
    assert _keys(engine) == 2
    assert run(engine, pruning) == 2
    assert _keys(engine) == 0
    engine.dispose()


def _expire(engine: Any, *names: str) -> None:
    keys = IdempotencyKey.__table__
    past = utcnow() - timedelta(seconds=1)
    with engine.begin() as conn:
        conn.execute(update(keys).where(keys.c.key.in_(names)).values(expires_at=past))  # type: ignore[attr-defined]


def _keys(engine: Any) -> int:
    with engine.connect() as conn:
        return int(conn.execute(select(func.count()).select_from(IdempotencyKey)).scalar_one())


def test_an_answer_not_kept_releases_the_key_for_a_retry(database_url: str) -> None:
    """429 (too many jobs) changed nothing and is not kept: the same key runs again later."""
    settings = Settings(database_url=database_url, max_active_jobs_per_key=1)
    job = {"environment": "hello_world", "epochs": 5, "seed": 1}
    with TestClient(create_app(settings)) as client:
        first = client.post("/v1/jobs", json=job).json()["id"]
        assert client.post("/v1/jobs", json=job, headers={KEY: "job-2"}).status_code == 429
        assert client.post(f"/v1/jobs/{first}/cancel").status_code == 200
        retried = client.post("/v1/jobs", json=job, headers={KEY: "job-2"})
        assert retried.status_code == 202 and "idempotent-replayed" not in retried.headers
        again = client.post("/v1/jobs", json=job, headers={KEY: "job-2"})
        assert again.headers["idempotent-replayed"] == "true" and again.json()["id"] == retried.json()["id"]


# Attempts that stopped: the key's row as a crash would leave it, made with the store's own calls.


def _claim_as_crashed(database_url: str, path: str, body: bytes, *, lease: float) -> store.Claimed:
    engine = make_engine(database_url)
    claimed = store.claim(
        engine, owner="", key="crash", fingerprint=fingerprint("POST", path, b"", body),
        request=f"POST {path}", ttl=timedelta(hours=1), lease=timedelta(seconds=lease),
    )  # fmt: skip
    engine.dispose()
    assert isinstance(claimed, store.Claimed)
    return claimed


def _decide_under(database_url: str, claimed: store.Claimed, policy: str) -> Any:
    """A decision written through the writer while `claimed`'s attempt runs (as the middleware sets it)."""

    async def run() -> Any:
        writer = Writer(make_engine(database_url))
        writer.start()
        current_fence.set(claimed.fence)
        try:
            return await writer.submit(Decide(policy, [1.0], greedy=False, record=True))
        finally:
            await writer.drain()
            writer.stop()

    return asyncio.run(run())


def _count_decisions(database_url: str) -> int:
    engine = create_engine(database_url)
    with engine.connect() as conn:
        count = int(conn.execute(text("SELECT count(*) FROM decisions")).scalar_one())
    engine.dispose()
    return count


def test_a_retry_after_a_crash_before_the_write_runs_it_once(client: TestClient, database_url: str) -> None:
    policy = _policy(client)
    path = f"/v1/policies/{policy}/decisions"
    _claim_as_crashed(database_url, path, b'{"state": [1]}', lease=0)  # claimed, then the process died
    retried = client.post(path, content=b'{"state": [1]}', headers=CRASHED)
    assert retried.status_code == 201 and "idempotent-replayed" not in retried.headers
    assert _count_decisions(database_url) == 1


def test_a_retry_after_a_crash_between_the_write_and_its_answer_is_409_not_a_second_write(
    client: TestClient, database_url: str
) -> None:
    policy = _policy(client)
    path = f"/v1/policies/{policy}/decisions"
    claimed = _claim_as_crashed(database_url, path, b'{"state": [1]}', lease=0)
    _decide_under(database_url, claimed, policy)  # written (and the key marked applied), never answered
    assert _count_decisions(database_url) == 1
    retried = client.post(path, content=b'{"state": [1]}', headers=CRASHED)
    assert retried.status_code == 409 and "was applied" in retried.json()["detail"]
    assert _count_decisions(database_url) == 1


def test_an_attempt_taken_over_by_a_retry_writes_nothing(client: TestClient, database_url: str) -> None:
    """The first attempt stalls past its lease; the retry takes the key and runs; the first one's
    write, when it finally comes, is refused in its own transaction (the writer's, and the ORM's)."""
    policy = _policy(client)
    path = f"/v1/policies/{policy}/decisions"
    stalled = _claim_as_crashed(database_url, path, b'{"state": [1]}', lease=0)
    retried = client.post(path, content=b'{"state": [1]}', headers=CRASHED)
    assert retried.status_code == 201
    late = _decide_under(database_url, stalled, policy)
    assert isinstance(late, Conflict) and "took this request over" in late.detail
    assert _count_decisions(database_url) == 1
    engine = make_engine(database_url)
    with pytest.raises(Conflict), transaction(make_sessionmaker(engine)) as session:
        store.hold_in_session(session, stalled.fence)
    engine.dispose()


def test_a_retry_waits_for_an_attempt_in_flight_then_409s_with_retry_after(database_url: str) -> None:
    settings = Settings(database_url=database_url, idempotency_wait_seconds=0.3)
    with TestClient(create_app(settings)) as client:
        policy = _policy(client)
        path = f"/v1/policies/{policy}/decisions"
        _claim_as_crashed(database_url, path, b'{"state": [1]}', lease=60)  # alive, and slow
        started = time.monotonic()
        answer = client.post(path, content=b'{"state": [1]}', headers=CRASHED)
        waited = time.monotonic() - started
    assert answer.status_code == 409 and answer.headers["retry-after"] == "1"
    assert "still in flight" in answer.json()["detail"] and waited >= 0.3
    assert _count_decisions(database_url) == 0


@pytest.mark.parametrize(
    "write", ["create a policy", "a job", "a decision", "a reward", "a refused reward (409)"]
)
def test_a_write_marks_its_key_applied_and_a_refusal_does_not(
    write: str, client: TestClient, database_url: str
) -> None:
    """The ORM routes (policies, jobs) and the writer's (decisions, rewards) alike."""
    path, body = WRITES[write](client, _policy(client))
    answer = client.post(path, json=body, headers={KEY: "marked"})
    engine = create_engine(database_url)
    with engine.connect() as conn:
        applied, status = conn.execute(text("SELECT applied_at, status FROM idempotency_keys")).one()
    engine.dispose()
    assert status == answer.status_code
    assert (applied is not None) == (answer.status_code < 400)
