"""The two doors of rank (service/personalizer/fast_rank.py and the FastAPI route) answer alike.

With keys required, the fast door serves one key's loop and FastAPI's route another key's: the same
eventId on two fresh loops gets the same answer, and every bad request the same error."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from starlette.routing import Mount

from service.auth.keys import create_key
from service.config import Settings
from service.db import make_sessionmaker, transaction
from service.personalizer import fast_rank
from tests.conftest import SharedApps
from tests.engines import engine_for
from tests.personalizer.conftest import BASE, actions, rank_body
from tests.personalizer.multislot_helpers import slot_body

KEY_HEADER = "Ocp-Apim-Subscription-Key"


@pytest.fixture
def keys(database_url: str) -> tuple[str, str]:
    with transaction(make_sessionmaker(engine_for(database_url))) as session:
        return create_key(session, "fast").token, create_key(session, "slow").token


@pytest.fixture
def secured(database_url: str, shared_apps: SharedApps) -> Iterator[TestClient]:
    with shared_apps.use(Settings(database_url=database_url, auth="required")) as c:
        yield c


def _personalizer(client: TestClient) -> FastAPI:
    app: Any = client.app
    return next(r.app for r in app.routes if isinstance(r, Mount) and r.path == "/personalizer")


def _post(client: TestClient, door: str, key: str | None, **kwargs: Any) -> tuple[int, Any]:
    """The answer of one door: the fast one, or FastAPI's (made to answer by an override, which
    the fast door declines, as it does for tests' overrides)."""
    overrides = _personalizer(client).dependency_overrides
    if door == "fastapi":
        overrides[_post] = lambda: None  # any override: the fast door steps aside
    try:
        headers = {**kwargs.pop("headers", {}), **({KEY_HEADER: key} if key is not None else {})}
        response = client.post(f"{BASE}/rank", headers=headers, **kwargs)
    finally:
        overrides.clear()
    return response.status_code, response.json()


def test_the_fast_door_answers_the_common_case(
    secured: TestClient, keys: tuple[str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[str] = []
    serve = fast_rank.serve_rank

    async def counted(*args: Any) -> bytes:
        calls.append("fast")
        return await serve(*args)

    monkeypatch.setattr(fast_rank, "serve_rank", counted)
    assert _post(secured, "fast", keys[0], json=rank_body(eventId="f1"))[0] == 201
    assert calls == ["fast"]
    assert _post(secured, "fastapi", keys[0], json=rank_body(eventId="f2"))[0] == 201
    assert calls == ["fast"]  # the override sent it to FastAPI's route


def test_both_doors_give_the_same_ranking_for_the_same_event_id(
    secured: TestClient, keys: tuple[str, str]
) -> None:
    for i in range(5):
        body = rank_body(eventId=f"same-{i}", excludedActions=["y"] if i % 2 else [])
        fast, slow = _post(secured, "fast", keys[0], json=body), _post(secured, "fastapi", keys[1], json=body)
        assert fast == slow
        assert fast[0] == 201


BAD: list[tuple[str, dict[str, Any]]] = [
    ("no actions", {"json": {"contextFeatures": [{"a": 1}]}}),
    ("empty actions", {"json": {"actions": []}}),
    ("51 actions", {"json": {"actions": actions(*[f"a{i}" for i in range(51)])}}),
    ("a number as features", {"json": {"actions": [{"id": "a", "features": [1]}]}}),
    ("a string as context", {"json": {"contextFeatures": "user", "actions": actions("a")}}),
    ("a long eventId", {"json": {"actions": actions("a"), "eventId": "e" * 257}}),
    ("an unknown excluded id", {"json": {"actions": actions("a"), "excludedActions": ["b"]}}),
    ("an infinite feature", {"content": b'{"actions": [{"id": "a", "features": [{"k": 1e999}]}]}'}),
    ("not JSON", {"content": b"{not json"}),
    ("null", {"content": b"null"}),
    ("a list", {"content": b"[1, 2]"}),
    ("text", {"content": b"{}", "headers": {"Content-Type": "text/plain"}}),
]


@pytest.mark.parametrize(("case", "request_"), BAD, ids=[name for name, _ in BAD])
def test_both_doors_refuse_a_bad_request_alike(
    secured: TestClient, keys: tuple[str, str], case: str, request_: dict[str, Any]
) -> None:
    def request() -> dict[str, Any]:
        out = {**request_, "headers": {**request_.get("headers", {})}}
        if "content" in out:
            out["headers"].setdefault("Content-Type", "application/json")
        return out

    fast, slow = _post(secured, "fast", keys[0], **request()), _post(secured, "fastapi", keys[0], **request())
    assert fast == slow
    assert fast[0] in (400, 422), case
    assert fast[1]["error"]["code"] == "BadRequest"


@pytest.mark.parametrize("key", [None, "pgs_wrong_key", ""])
def test_both_doors_refuse_a_missing_or_wrong_key_alike(secured: TestClient, key: str | None) -> None:
    fast = _post(secured, "fast", key, json=rank_body())
    assert fast == _post(secured, "fastapi", key, json=rank_body())
    assert fast[0] == 401


MULTI_SLOT_PATHS = ["/personalizer/v1.1-preview.1/multislot/rank", "/personalizer/multislot/rank"]


def _post_slots(client: TestClient, door: str, key: str, path: str, **kwargs: Any) -> tuple[int, Any]:
    """`_post` for multi-slot rank, in either shape."""
    overrides = _personalizer(client).dependency_overrides
    if door == "fastapi":
        overrides[_post_slots] = lambda: None
    params = {} if "v1.1" in path else {"api-version": "2022-09-01-preview"}
    try:
        response = client.post(path, headers={KEY_HEADER: key}, params=params, **kwargs)
    finally:
        overrides.clear()
    return response.status_code, response.json()


@pytest.mark.parametrize("path", MULTI_SLOT_PATHS)
def test_both_doors_of_multi_slot_rank_answer_alike(
    secured: TestClient, keys: tuple[str, str], monkeypatch: pytest.MonkeyPatch, path: str
) -> None:
    calls: list[str] = []
    serve = fast_rank.serve_multi_slot_rank

    async def counted(*args: Any) -> bytes:
        calls.append("fast")
        return await serve(*args)

    monkeypatch.setattr(fast_rank, "serve_multi_slot_rank", counted)
    for i in range(4):
        fast = _post_slots(secured, "fast", keys[0], path, json=slot_body(eventId=f"m{i}"))
        slow = _post_slots(secured, "fastapi", keys[1], path, json=slot_body(eventId=f"m{i}"))
        assert fast == slow and fast[0] == 201
    assert calls == ["fast"] * 4
    bad = [
        slot_body(slots=[]),
        slot_body(eventId="m0"),
        {"actions": "nope", "slots": []},
        slot_body(actions=[]),
    ]
    for body in bad:
        assert _post_slots(secured, "fast", keys[0], path, json=body) == _post_slots(
            secured, "fastapi", keys[1], path, json=body
        )
