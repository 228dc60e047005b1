"""The hot routes' two doors (service/api/fast_routes.py and the FastAPI routes) answer alike.

Every comparison runs on one app and one database: the FastAPI door is forced by a dependency
override of a function no route uses (FastRoutes declines every request of an app with
overrides), which changes nothing else.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import anyio
import pytest
from fastapi import APIRouter, Depends, FastAPI
from fastapi.testclient import TestClient
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.fast_routes import FastRoute, add_fast_routes
from service.app import create_app
from service.config import Settings
from service.errors import NotFound
from service.policies.router import FAST_ROUTES
from service.policies.schemas import BatchRewardOut, DecisionCreate, DecisionOut, RewardOut
from tests.conftest import SharedApps


def _unused() -> None:
    """A dependency no route has: overriding it only turns the fast door off."""


class RoutedSpy:
    """Records, per request, whether FastAPI's router handled it (it sets `endpoint` in the scope)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        self.routed: list[bool] = []

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        await self.app(scope, receive, send)
        if scope["type"] == "http":
            self.routed.append("endpoint" in scope)


class Doors:
    def __init__(self, client: TestClient, spy: RoutedSpy) -> None:
        self.client, self.spy = client, spy

    def post(self, path: str, content: bytes, headers: dict[str, str], *, fast: bool) -> Any:
        overrides = self.spy.app.dependency_overrides  # type: ignore[attr-defined]
        if fast:
            overrides.clear()
        else:
            overrides[_unused] = _unused
        try:
            return self.client.post(path, content=content, headers=headers)
        finally:
            overrides.clear()


@pytest.fixture
def doors(settings: Settings, shared_apps: SharedApps) -> Iterator[Doors]:
    with shared_apps.use(settings, RoutedSpy) as client:
        spy = client.app
        assert isinstance(spy, RoutedSpy)
        spy.routed.clear()  # this test's requests only
        yield Doors(client, spy)


JSON = {"content-type": "application/json"}
GREEDY = b'{"state": [1], "mode": "greedy", "record": false}'
BAD_BODIES: dict[str, tuple[bytes, dict[str, str]]] = {
    "malformed JSON": (b'{"state": [1,', JSON),
    "NaN": (b'{"state": [NaN]}', JSON),
    "Infinity": (b'{"state": [Infinity]}', JSON),
    "a number too large for a float": (b'{"state": [1e400]}', JSON),
    "a wrong type": (b'{"state": "lots"}', JSON),
    "a number in a string": (b'{"state": ["1.5"], "mode": "greedy", "record": false}', JSON),
    "a boolean for a number": (b'{"state": [true], "mode": "greedy", "record": false}', JSON),
    "an unknown field": (b'{"state": [1], "bonus": 2}', JSON),
    "a missing field": (b"{}", JSON),
    "an array body": (b"[1, 2]", JSON),
    "a string body": (b'"state"', JSON),
    "null": (b"null", JSON),
    "an empty body": (b"", JSON),
    "no content type": (b'{"state": [1]}', {}),
    "text/plain": (b'{"state": [1]}', {"content-type": "text/plain"}),
    "a +json type": (GREEDY, {"content-type": "application/merge-patch+json"}),
    "UTF-16": (GREEDY.decode().encode("utf-16"), JSON),
    "a wrong mode": (b'{"state": [1], "mode": "best"}', JSON),
    "a state of the wrong length": (b'{"state": [1, 2]}', JSON),
    "a greedy dry run": (GREEDY, JSON),
    "with a charset": (GREEDY, {"content-type": "application/json; charset=utf-8"}),
}  # fmt: skip
"""Bodies that may succeed are greedy dry runs, whose answers are the same from either door."""


def _answer(response: Any) -> tuple[int, str, Any]:
    return response.status_code, response.headers["content-type"], response.json()


def _policy(doors: Doors) -> str:
    policy: str = doors.client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
    return policy


@pytest.mark.parametrize("case", list(BAD_BODIES))
def test_a_decision_is_answered_alike_by_both_doors(case: str, doors: Doors) -> None:
    path = f"/v1/policies/{_policy(doors)}/decisions"
    content, headers = BAD_BODIES[case]
    fast = doors.post(path, content, headers, fast=True)
    plain = doors.post(path, content, headers, fast=False)
    assert _answer(fast) == _answer(plain)
    if fast.status_code < 300:
        DecisionOut.model_validate(fast.json())


@pytest.mark.parametrize(
    "path",
    [
        "/v1/policies/{p}/decisions",
        "/v1/decisions/{d}/reward",
        "/v1/policies/{p}/rewards",
        "/v1/policies/{p}/decisions/batch",
    ],
)
@pytest.mark.parametrize("case", ["unknown id", "id off the pattern", "wrong body", "not JSON"])
def test_errors_of_every_hot_route_are_answered_alike(path: str, case: str, doors: Doors) -> None:
    policy = _policy(doors)
    ident = {"unknown id": "nope", "id off the pattern": "a%20b"}.get(case, policy)
    url = path.format(p=ident, d=ident)
    bodies = {"/v1/policies/{p}/decisions": b'{"state": [1]}', "/v1/decisions/{d}/reward": b'{"reward": 1}',
              "/v1/policies/{p}/rewards": b'{"rewards": [{"decision_id": "nope", "reward": 1}]}',
              "/v1/policies/{p}/decisions/batch": b'{"states": [[1], [1, 2]]}'}  # fmt: skip
    content = {"wrong body": b'{"reward": "high", "state": 1}', "not JSON": b"{"}.get(case, bodies[path])
    fast, plain = (doors.post(url, content, JSON, fast=f) for f in (True, False))
    assert fast.status_code >= 400 and fast.headers["content-type"] == "application/problem+json"
    assert _answer(fast) == _answer(plain)


def test_successful_answers_of_both_doors_have_the_documented_shapes(doors: Doors) -> None:
    policy = _policy(doors)
    url = f"/v1/policies/{policy}/decisions"
    answers = {f: [doors.post(url, b'{"state": [1]}', JSON, fast=f).json() for _ in range(3)] for f in (1, 0)}
    for fast in (1, 0):
        decisions = [DecisionOut.model_validate(a) for a in answers[fast]]
        assert all(d.recorded and d.id for d in decisions)
        one = doors.post(f"/v1/decisions/{decisions[0].id}/reward", b'{"reward": 1}', JSON, fast=bool(fast))
        assert one.status_code == 200
        RewardOut.model_validate(one.json())
        batch = (
            b'{"rewards": [{"decision_id": "%s", "reward": 1}, {"decision_id": "%s", "reward": -1}]}'
            % (decisions[1].id.encode(), decisions[2].id.encode())  # type: ignore[union-attr]
        )
        many = doors.post(f"/v1/policies/{policy}/rewards", batch, JSON, fast=bool(fast))
        assert many.status_code == 200
        assert BatchRewardOut.model_validate(many.json()).count == 2
    version = doors.client.get(f"/v1/policies/{policy}").json()["version"]
    assert version == 4  # two single rewards and two batches, each one update, whichever door


def test_a_batch_decision_is_answered_alike_by_both_doors(doors: Doors) -> None:
    url = f"/v1/policies/{_policy(doors)}/decisions/batch"
    body = b'{"states": [[1], [1], [1]], "mode": "greedy", "record": false}'  # the same answer twice
    fast, plain = (doors.post(url, body, JSON, fast=f) for f in (True, False))
    assert fast.status_code == 201 and _answer(fast) == _answer(plain)
    assert len(fast.json()["decisions"]) == 3


def test_the_common_case_never_reaches_fastapis_router(doors: Doors) -> None:
    url = f"/v1/policies/{_policy(doors)}/decisions"
    doors.spy.routed.clear()
    doors.post(url, b'{"state": [1]}', JSON, fast=True)  # fast
    doors.post(url, b'{"state": [1, 2]}', JSON, fast=True)  # a domain error: still the fast door
    doors.post(url, b'{"state": "x"}', JSON, fast=True)  # a validation error: still the fast door
    doors.post(url, b'{"state": [1]}', {"content-type": "text/plain"}, fast=True)  # declined
    doors.post(url, b'{"state": [1]}', JSON, fast=False)  # the FastAPI door
    assert doors.spy.routed == [False, False, False, True, True]


def test_every_fast_route_is_a_documented_route_with_the_same_body_model(settings: Settings) -> None:
    schema = create_app(settings).openapi()
    for route in FAST_ROUTES:
        operation = schema["paths"][route.path]["post"]
        ref = operation["requestBody"]["content"]["application/json"]["schema"]["$ref"]
        assert ref.rsplit("/", 1)[-1] == route.body.__name__
        assert str(route.status_code) in operation["responses"]


def test_a_client_gone_mid_body_gets_fastapis_answer_not_a_500(settings: Settings) -> None:
    app = create_app(settings)
    messages: list[Message] = [
        {"type": "http.request", "body": b'{"sta', "more_body": True},
        {"type": "http.disconnect"},
    ]
    sent: list[Message] = []

    async def receive() -> Message:
        return messages.pop(0) if messages else {"type": "http.disconnect"}

    async def send(message: Message) -> None:
        sent.append(message)

    path = "/v1/policies/abc/decisions"
    scope = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
        "scheme": "http", "path": path, "raw_path": path.encode(), "root_path": "",
        "query_string": b"", "headers": [(b"content-type", b"application/json")],
        "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80), "state": {},
    }  # fmt: skip
    with TestClient(app):  # lifespan
        anyio.run(app, scope, receive, send)
    statuses = [m["status"] for m in sent if m["type"] == "http.response.start"]
    assert statuses == [400], statuses  # FastAPI's answer to a cut body, never a 500


def refuse() -> None:
    raise NotFound("refused by an application-wide dependency")


def test_an_application_with_dependencies_of_its_own_is_answered_by_fastapi(settings: Settings) -> None:
    """The fast door cannot know what an app-wide dependency (an authentication check, say) would
    do, so an app that has any is not fast-routed at all."""
    app = create_app(settings)
    app.router.dependencies.append(Depends(refuse))
    spy = RoutedSpy(app)
    with TestClient(spy) as client:  # type: ignore[arg-type]
        client.post("/v1/policies/abc/decisions", json={"state": [1]})
    assert spy.routed == [True]


def test_a_fast_route_whose_route_has_its_own_dependency_is_refused_at_start_up() -> None:
    router = APIRouter(prefix="/v1")

    @router.post("/things/{thing_id}", dependencies=[Depends(refuse)])
    async def thing(thing_id: str) -> dict[str, str]:
        return {"id": thing_id}

    async def handler(request: Any, params: dict[str, str], body: Any) -> Any:
        return {}

    with pytest.raises(ValueError, match="dependencies of its own"):
        add_fast_routes(FastAPI(), router, [FastRoute("/v1/things/{thing_id}", DecisionCreate, handler)])
    with pytest.raises(ValueError, match="without a FastAPI route"):
        add_fast_routes(FastAPI(), router, [FastRoute("/v1/other/{x}", DecisionCreate, handler)])
