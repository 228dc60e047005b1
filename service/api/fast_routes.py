"""The hot routes' common case, answered before FastAPI's routing, on public APIs only.

A decision or a reward is a few microseconds of work in the writer's batch; between the
service's middleware and a route's handler, Starlette and FastAPI add their exception
middleware, an exit stack, the router's matching and the dependency resolution of each
request, which profiles showed to be most of a decision's cost outside the database. For a
`FastRoute`, `FastRoutes` (an ASGI middleware inside the service's own, so request ids, metrics,
authentication and the body limit see every request as before) matches the path itself,
validates the body exactly as FastAPI does (`orjson.loads`, then the model's
`model_validate(..., from_attributes=True)`, FastAPI's own call), calls the route's handler and
writes the JSON answer.

One declaration, two doors: each fast route is also an ordinary FastAPI route (same path, same
models; the OpenAPI schema and the docs page come from it), and both doors call the same handler
function with the same dependencies (`get_writer`, `caller_of`), render validation errors and
domain errors with the same functions (`service.api.problems`), and shape the answer with the same
function. The fast door declines, and FastAPI answers, whatever is not the common case: another
content type, an empty body, a body that is not JSON (FastAPI's parser names the position), a
path parameter outside the id alphabet, and an application with dependency overrides (tests).
tests/test_fast_routes.py compares the two doors' answers case by case.
"""

from __future__ import annotations

import re
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Any

import orjson
from fastapi import APIRouter, FastAPI
from fastapi.routing import APIRoute
from pydantic import BaseModel, ValidationError
from starlette.requests import Request
from starlette.types import ASGIApp, Receive, Scope, Send

from service.api.asgi import read_body, replay_body, route_path
from service.api.problems import domain_problem, validation_problem
from service.errors import DomainError

Handler = Callable[[Request, dict[str, str], Any], Awaitable[Any]]
"""(request, path parameters, validated body) -> the JSON-serialisable answer, or its JSON text
(bytes) when the handler writes it itself (a batch decision's, service/policies/batch_json.py)."""
ID_SEGMENT = "[A-Za-z0-9_-]{1,64}"  # service.schemas.ID_PATTERN: anything else, FastAPI answers (422)
JSON_TYPES = frozenset({b"application/json", b"application/json;charset=utf-8"})
JSON_HEADERS = [(b"content-type", b"application/json")]


@dataclass(frozen=True)
class FastRoute:
    """A POST route of the API whose common case `FastRoutes` answers."""

    path: str
    """The FastAPI route's full path template, e.g. ``/v1/policies/{policy_id}/decisions``."""
    body: type[BaseModel]
    handler: Handler
    status_code: int = 200

    @property
    def pattern(self) -> re.Pattern[str]:
        return re.compile("^" + re.sub(r"\{(\w+)\}", rf"(?P<\1>{ID_SEGMENT})", self.path) + "$")


class FastRoutes:
    """ASGI middleware: the `FastRoute`s' common case (see the module), everything else to `app`."""

    def __init__(self, app: ASGIApp, routes: Sequence[tuple[FastRoute, APIRoute]]) -> None:
        self.app = app
        self.routes = [(route.pattern, route, api_route) for route, api_route in routes]

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "POST" or _has_other_dependencies(scope["app"]):
            await self.app(scope, receive, send)
            return
        path = route_path(scope)
        for pattern, route, api_route in self.routes:
            match = pattern.match(path)
            if match is not None:
                await self._answer(route, api_route, match.groupdict(), scope, receive, send)
                return
        await self.app(scope, receive, send)

    async def _answer(
        self, route: FastRoute, api_route: APIRoute, params: dict[str, str], scope: Scope, receive: Receive,
        send: Send,
    ) -> None:  # fmt: skip
        data = await json_body(self.app, scope, receive, send)
        if data is None:
            return
        scope["route"], scope["path_params"] = api_route, params  # as the router sets them (metrics)
        request = Request(scope, receive, send)
        try:
            body = route.body.model_validate(data, from_attributes=True)
        except ValidationError as exc:
            await validation_problem(_in_body(exc))(scope, receive, send)
            return
        try:
            answer = await route.handler(request, params, body)
        except DomainError as exc:
            await domain_problem(exc)(scope, receive, send)
            return
        content = answer if isinstance(answer, bytes) else orjson.dumps(answer)
        await send({"type": "http.response.start", "status": route.status_code, "headers": [
            *JSON_HEADERS, (b"content-length", str(len(content)).encode())
        ]})  # fmt: skip
        await send({"type": "http.response.body", "body": content})


async def json_body(app: ASGIApp, scope: Scope, receive: Receive, send: Send) -> Any:
    """A JSON request's body, parsed; None once `app` has been given the request instead: another
    content type, a client gone mid-body, an empty, `null` or not-JSON body (FastAPI answers those
    as it would, 400 or 422 with its parser's words). The prelude of every fast door's answer
    (`FastRoutes`, service/personalizer/fast_rank.py)."""
    content_type = next((v for k, v in scope["headers"] if k == b"content-type"), b"")
    if content_type.lower().replace(b" ", b"") not in JSON_TYPES:
        await app(scope, receive, send)
        return None
    raw = await read_body(receive)
    if raw is None:  # the client went away mid-body
        await app(scope, replay_body(b"", receive, disconnected=True), send)
        return None
    try:
        data = orjson.loads(raw) if raw else None
    except orjson.JSONDecodeError:
        data = None
    if data is None:
        await app(scope, replay_body(raw, receive), send)
    return data


def add_fast_routes(app: FastAPI, router: APIRouter, routes: Sequence[FastRoute]) -> None:
    """Answer `routes` with `FastRoutes`; each must be a POST route of `router` (its other door),
    which `app` includes with no prefix or dependencies of the inclusion's own.

    Call it before adding the application's own middleware, so that `FastRoutes` is inside them."""
    api_routes = {r.path: r for r in router.routes if isinstance(r, APIRoute) and "POST" in (r.methods or ())}
    missing = [r.path for r in routes if r.path not in api_routes]
    if missing:
        raise ValueError(f"fast routes without a FastAPI route of the same path: {missing}")
    # The fast door calls the handler with the dependencies its FastAPI route declares; one added to
    # the route or its router (an authentication check, say) must not be skipped: refuse, loudly.
    guarded = [r.path for r in routes if router.dependencies or api_routes[r.path].dependencies]
    if guarded:
        raise ValueError(f"fast routes whose route or router has dependencies of its own: {guarded}")
    app.add_middleware(FastRoutes, routes=[(r, api_routes[r.path]) for r in routes])


def _has_other_dependencies(app: FastAPI) -> bool:
    """Dependency overrides (tests) or application-wide dependencies: FastAPI's door must answer."""
    return bool(app.dependency_overrides or app.router.dependencies)


def _in_body(exc: ValidationError) -> list[dict[str, Any]]:
    """The errors as FastAPI reports a body's: located under ``body``."""
    return [{**err, "loc": ("body", *err["loc"])} for err in exc.errors(include_url=False)]
