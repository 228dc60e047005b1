"""HotRoute answers exactly as FastAPI's own handler does, and the hot routes use its fast path."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated, Any

import anyio
import pytest
from fastapi import APIRouter, Depends, FastAPI, Path, Request
from fastapi.responses import JSONResponse
from fastapi.testclient import TestClient
from pydantic import BaseModel
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import NotFound
from service.hot_routes import HotRoute, hot_post, include_hot_router
from service.policies.router import router as policies_router
from service.problems import install_error_handlers
from service.schemas import ID_PATTERN, Body, Finite


class ItemIn(Body):
    values: list[Finite]
    label: str = "x"


class ItemOut(BaseModel):
    item_id: str
    total: float
    label: str
    seen_by: str


def app_state_name(request: Request) -> str:
    name: str = request.app.state.name
    return name


async def async_dependency(request: Request) -> int:
    return len(request.url.path)


NameDep = Annotated[str, Depends(app_state_name)]
LengthDep = Annotated[int, Depends(async_dependency)]
ItemId = Annotated[str, Path(pattern=ID_PATTERN)]


def make_app(hot: bool, **fastapi_kwargs: Any) -> FastAPI:
    app = FastAPI(**fastapi_kwargs)
    app.state.name = "state"
    install_error_handlers(app)
    router = APIRouter(prefix="/v1")
    post = (lambda path, **kw: hot_post(router, path, **kw)) if hot else router.post

    @post("/items/{item_id}", status_code=201, response_model=ItemOut)
    async def create(item_id: ItemId, body: ItemIn, name: NameDep, length: LengthDep) -> ItemOut:
        if item_id == "missing":
            raise NotFound("There is no item missing.")
        return ItemOut(item_id=item_id, total=sum(body.values) + length, label=body.label, seen_by=name)

    app.state.routes = router.routes
    app.state.routed = []  # requests that went on to FastAPI's routing
    if hot:
        app.add_middleware(RoutingSpy, seen=app.state.routed)  # inside HotDispatch
        include_hot_router(app, router)
    else:
        app.include_router(router)
    return app


class RoutingSpy:
    """Inside HotDispatch: records the requests it handed on to FastAPI."""

    def __init__(self, app: ASGIApp, seen: list[str]) -> None:
        self.app, self.seen = app, seen

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            self.seen.append(scope["path"])
        await self.app(scope, receive, send)


JSON = {"content-type": "application/json"}
REQUESTS: dict[str, tuple[str, bytes, dict[str, str]]] = {
    "valid": ("/v1/items/a1", b'{"values": [1, 2.5], "label": "y"}', JSON),
    "valid with a charset": (
        "/v1/items/a1",
        b'{"values": [1]}',
        {"content-type": "application/json; charset=utf-8"},
    ),
    "a domain error": ("/v1/items/missing", b'{"values": [1]}', JSON),
    "a path parameter off the pattern": ("/v1/items/a%20b", b'{"values": [1]}', JSON),
    "malformed JSON": ("/v1/items/a1", b'{"values": [1,', JSON),
    "NaN": ("/v1/items/a1", b'{"values": [NaN]}', JSON),
    "Infinity": ("/v1/items/a1", b'{"values": [Infinity]}', JSON),
    "a number too large for a float": ("/v1/items/a1", b'{"values": [1e400]}', JSON),
    "a wrong type": ("/v1/items/a1", b'{"values": "lots"}', JSON),
    "a number in a string": ("/v1/items/a1", b'{"values": ["1.5"]}', JSON),
    "an unknown field": ("/v1/items/a1", b'{"values": [1], "bonus": 2}', JSON),
    "a missing field": ("/v1/items/a1", b"{}", JSON),
    "an array body": ("/v1/items/a1", b"[1, 2]", JSON),
    "an empty body": ("/v1/items/a1", b"", JSON),
    "no content type": ("/v1/items/a1", b'{"values": [1]}', {}),
    "text/plain": ("/v1/items/a1", b'{"values": [1]}', {"content-type": "text/plain"}),
    "a +json type": ("/v1/items/a1", b'{"values": [1]}', {"content-type": "application/merge-patch+json"}),
    "UTF-16": ("/v1/items/a1", '{"values": [1]}'.encode("utf-16"), JSON),
}


@pytest.fixture(scope="module")
def clients() -> Iterator[tuple[TestClient, TestClient]]:
    with TestClient(make_app(hot=True)) as hot, TestClient(make_app(hot=False)) as plain:
        yield hot, plain


def _answer(response: Any) -> tuple[int, str, Any]:
    return response.status_code, response.headers["content-type"], response.json()


@pytest.mark.parametrize("case", list(REQUESTS))
def test_a_hot_route_answers_as_fastapi_does(case: str, clients: tuple[TestClient, TestClient]) -> None:
    hot, plain = clients
    path, content, headers = REQUESTS[case]
    assert _answer(hot.post(path, content=content, headers=headers)) == _answer(
        plain.post(path, content=content, headers=headers)
    )


def test_the_route_compared_takes_the_fast_path(clients: tuple[TestClient, TestClient]) -> None:
    hot, _ = clients
    assert [r.fast for r in hot.app.state.routes if isinstance(r, HotRoute)] == [True]  # type: ignore[attr-defined]


# (pydantic's JSON mode reads a number in a string as FastAPI does: both answer 201)
DISPATCHED = {"valid", "valid with a charset", "a domain error", "a number in a string"}


@pytest.mark.parametrize("case", list(REQUESTS))
def test_the_common_case_is_answered_before_fastapis_routing(
    case: str, clients: tuple[TestClient, TestClient]
) -> None:
    """HotDispatch answers valid requests (and domain errors) itself; all else goes on to FastAPI,
    body included, which is why the answers above are the same."""
    hot, _ = clients
    routed: list[str] = hot.app.state.routed  # type: ignore[attr-defined]
    path, content, headers = REQUESTS[case]
    before = len(routed)
    hot.post(path, content=content, headers=headers)
    assert (len(routed) == before) == (case in DISPATCHED), case


def test_other_methods_and_paths_go_to_fastapi(clients: tuple[TestClient, TestClient]) -> None:
    hot, plain = clients
    routed: list[str] = hot.app.state.routed  # type: ignore[attr-defined]
    before = len(routed)
    for method, path in [("GET", "/v1/items/a1"), ("POST", "/v1/items/a1/more"), ("POST", "/v2/items/a1")]:
        a = hot.request(method, path, json={"values": [1]})
        b = plain.request(method, path, json={"values": [1]})
        assert _answer(a) == _answer(b), (method, path)
    assert len(routed) == before + 3


def refuse(request: Request) -> None:
    raise NotFound("refused by an application-wide dependency")


def test_application_dependencies_are_not_skipped() -> None:
    """An app-wide dependency (an authentication check, say) runs for the hot routes too."""
    app = make_app(hot=True, dependencies=[Depends(refuse)])
    with TestClient(app) as client:
        r = client.post("/v1/items/a1", json={"values": [1]})
    assert r.status_code == 404 and r.json()["detail"] == "refused by an application-wide dependency"
    assert app.state.routed == ["/v1/items/a1"]  # FastAPI answered


def test_the_applications_own_handler_answers_a_domain_error() -> None:
    app = make_app(hot=True)

    @app.exception_handler(NotFound)
    async def teapot(_request: Request, exc: NotFound) -> JSONResponse:
        return JSONResponse({"custom": exc.detail}, status_code=418)

    with TestClient(app) as client:
        r = client.post("/v1/items/missing", json={"values": [1]})
    assert (r.status_code, r.json()) == (418, {"custom": "There is no item missing."})
    assert app.state.routed == []  # answered by HotDispatch, with the app's handler


def test_a_client_gone_mid_body_gets_fastapis_answer_not_a_500() -> None:
    app = make_app(hot=True)
    messages: list[Message] = [
        {"type": "http.request", "body": b'{"val', "more_body": True},
        {"type": "http.disconnect"},
    ]
    sent: list[Message] = []

    async def receive() -> Message:
        return messages.pop(0) if messages else {"type": "http.disconnect"}

    async def send(message: Message) -> None:
        sent.append(message)

    scope = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
        "scheme": "http", "path": "/v1/items/a1", "raw_path": b"/v1/items/a1", "root_path": "",
        "query_string": b"", "headers": [(b"content-type", b"application/json")],
        "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80), "state": {},
    }  # fmt: skip
    with TestClient(app):  # lifespan
        anyio.run(app, scope, receive, send)
    statuses = [m["status"] for m in sent if m["type"] == "http.response.start"]
    assert statuses == [400], statuses  # FastAPI's answer to a cut body, never a 500
    assert app.state.routed == ["/v1/items/a1"]


def test_a_hot_route_is_documented_as_fastapi_documents_it(clients: tuple[TestClient, TestClient]) -> None:
    hot, plain = clients
    assert hot.get("/openapi.json").json() == plain.get("/openapi.json").json()


def test_dependency_overrides_are_honoured() -> None:
    app = make_app(hot=True)
    app.dependency_overrides[app_state_name] = lambda: "override"
    with TestClient(app) as client:
        response = client.post("/v1/items/a1", json={"values": [1]})
    assert response.status_code == 201 and response.json()["seen_by"] == "override"


CLOSED: list[bool] = []


def session() -> Iterator[str]:
    yield "session"
    CLOSED.append(True)


def test_a_dependency_that_yields_keeps_fastapis_handler() -> None:
    router = APIRouter(route_class=HotRoute)

    @router.post("/things", response_model=ItemOut)
    async def thing(body: ItemIn, s: Annotated[str, Depends(session)]) -> ItemOut:
        return ItemOut(item_id="t", total=sum(body.values), label=body.label, seen_by=s)

    app = FastAPI()
    app.include_router(router)
    with TestClient(app) as client:
        assert client.post("/things", json={"values": [2]}).json()["seen_by"] == "session"
    assert CLOSED == [True]
    assert not any(isinstance(r, HotRoute) and r.fast for r in router.routes)


def test_the_decision_and_reward_routes_take_the_fast_path() -> None:
    hot = {r.path: r.fast for r in policies_router.routes if isinstance(r, HotRoute)}
    assert hot == {
        "/v1/policies/{policy_id}/decisions": True,
        "/v1/decisions/{decision_id}/reward": True,
        "/v1/policies/{policy_id}/rewards": True,
    }
