"""A lighter request handler for the hot routes (decisions and rewards), same contract.

A `HotRoute` is an ordinary FastAPI route: the same path, OpenAPI schema, request and response
models, and FastAPI's own handler is kept. What changes is the common case, a JSON body of the
route's model with valid path parameters: it is validated with `Model.model_validate_json`
(one pass over the bytes), the route's dependencies are called directly, and the result is
serialised once. That skips FastAPI's dependency resolution, which profiles showed to be the
largest part of a decision's cost outside the database.

Whatever is not that case goes to FastAPI's handler, unchanged: another content type, an empty
body, a path parameter or a body that fails validation (so 400/422 answers and their field errors
are exactly FastAPI's), dependency overrides (tests). A route only gets the fast path when every
parameter is one it can resolve exactly as FastAPI would: path parameters, one body model, and
dependencies that take nothing but the `Request` (e.g. "the writer from app.state"). Any other
dependency (one that yields, reads headers, or has its own dependencies) keeps the whole route
on FastAPI's handler, so a dependency added later, an authentication check for instance, is
never skipped. One difference is deliberate: a plain `def` dependency is called on the event
loop, where FastAPI would hand it to its thread pool; the request-only dependencies of the hot
routes only read request state (app.state, the scope), and a thread hop would cost more.

`HotDispatch` goes one step further: an ASGI middleware, inside the service's own, that matches
the hot routes' paths itself and calls their fast path before FastAPI's routing (see the class).
"""

from __future__ import annotations

import inspect
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass
from typing import Any, TypeVar

from fastapi import APIRouter, FastAPI, Request, Response
from fastapi import routing as fastapi_routing
from fastapi.dependencies.models import Dependant
from pydantic import BaseModel, TypeAdapter, ValidationError
from starlette._utils import get_route_path
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import DomainError
from service.problems import domain_problem

Handler = Callable[[Request], Coroutine[Any, Any, Response]]
F = TypeVar("F", bound=Callable[..., Any])
JSON = "application/json"


@dataclass(frozen=True)
class _Plan:
    """How to call one endpoint without FastAPI's dependency resolution."""

    endpoint: Callable[..., Awaitable[Any]]
    path_params: list[tuple[str, Any]]  # (name, FastAPI's field, which validates it)
    body_name: str
    body_model: type[BaseModel]
    request_name: str | None
    dependencies: list[tuple[str, Callable[[Request], Any], bool]]  # (name, call, is async)
    status_code: int
    response: TypeAdapter[Any]  # the response model, for an endpoint that returns no Response


def _only_request(dep: Dependant) -> bool:
    """A dependency that FastAPI would call with just the request, every time the same way."""
    call = dep.call
    return (
        call is not None
        and dep.name is not None
        and not (inspect.isgeneratorfunction(call) or inspect.isasyncgenfunction(call))
        and getattr(dep, "scope", None) != "lifespan"
        and not (dep.path_params or dep.query_params or dep.header_params or dep.cookie_params)
        and not (dep.body_params or dep.dependencies)
        and dep.request_param_name is not None
        and not (dep.websocket_param_name or dep.http_connection_param_name or dep.response_param_name)
        and not (dep.background_tasks_param_name or dep.security_scopes_param_name)
    )


def _plan(route: Any) -> _Plan | None:
    """The fast plan of an APIRoute (or FastAPI's per-inclusion view of it), or None."""
    dep: Dependant = route.dependant
    call = dep.call
    if call is None or not inspect.iscoroutinefunction(call) or getattr(route, "_embed_body_fields", False):
        return None
    if dep.query_params or dep.header_params or dep.cookie_params or len(dep.body_params) != 1:
        return None
    if dep.websocket_param_name or dep.http_connection_param_name or dep.response_param_name:
        return None
    if dep.background_tasks_param_name or dep.security_scopes_param_name:
        return None
    body = dep.body_params[0]
    model = body.field_info.annotation
    if not (isinstance(model, type) and issubclass(model, BaseModel)):
        return None
    if not all(_only_request(d) for d in dep.dependencies):
        return None
    response_model = getattr(route, "response_model", None)
    if response_model is None:
        return None
    return _Plan(
        endpoint=call,
        path_params=[(p.name, p) for p in dep.path_params],
        body_name=body.name,
        body_model=model,
        request_name=dep.request_param_name,
        dependencies=[(d.name, d.call, inspect.iscoroutinefunction(d.call)) for d in dep.dependencies],  # type: ignore[misc]
        status_code=route.status_code or 200,
        response=TypeAdapter(response_model),
    )


def _effective(route: HotRoute) -> Any:
    """The route as this inclusion sees it: FastAPI >= 0.16x builds one handler per inclusion of
    a router, with the including router's dependencies merged into a context object."""
    var = getattr(fastapi_routing, "_effective_route_context_var", None)
    context = var.get() if var is not None else None
    if context is not None and getattr(context, "original_route", None) is route:
        return context
    return route


FastPath = Callable[[Request], Coroutine[Any, Any, Response | None]]


class HotRoute(fastapi_routing.APIRoute):
    """An APIRoute whose common case skips FastAPI's dependency resolution (see the module)."""

    fast = False
    """Whether the handler built last has the fast path (tests check that the hot routes do)."""

    def get_route_handler(self) -> Handler:
        standard = super().get_route_handler()
        route = _effective(self)
        plan = _plan(route)
        self.fast = plan is not None
        if plan is None:
            return standard
        fast = _fast_path(plan, getattr(route, "dependency_overrides_provider", None))

        async def handler(request: Request) -> Response:
            response = await fast(request)
            return response if response is not None else await standard(request)

        return handler


def _fast_path(plan: _Plan, overrides: Any) -> FastPath:
    """The common case of a route, or None when FastAPI's handler must answer (the body, once
    read, is kept on the request for it)."""

    async def fast(request: Request) -> Response | None:
        if overrides is not None and getattr(overrides, "dependency_overrides", None):
            return None
        content_type = next((v for k, v in request.scope["headers"] if k == b"content-type"), b"")
        if content_type != _JSON and content_type.lower().replace(b" ", b"") not in _JSON_TYPES:
            return None
        try:
            raw = await _body(request)
        except ClientDisconnect:  # the client went away mid-body: FastAPI answers that (400)
            return None
        if not raw:
            return None
        values: dict[str, Any] = {}
        for name, field in plan.path_params:
            value, errors = field.validate(request.path_params.get(name), {}, loc=("path", name))
            if errors:
                return None
            values[name] = value
        try:
            values[plan.body_name] = plan.body_model.model_validate_json(raw)
        except ValidationError:
            return None
        if plan.request_name is not None:
            values[plan.request_name] = request
        for name, call, is_async in plan.dependencies:
            values[name] = (await call(request)) if is_async else call(request)
        result = await plan.endpoint(**values)
        if isinstance(result, Response):
            return result
        content = plan.response.dump_json(plan.response.validate_python(result, from_attributes=True))
        return Response(content, status_code=plan.status_code, media_type=JSON)

    return fast


def include_hot_router(app: FastAPI, router: APIRouter) -> None:
    """`app.include_router(router)`, its hot routes answered by HotDispatch.

    Include it this way, with no dependencies of the inclusion's own (HotDispatch would not see
    them), and before adding the application's middleware, so that HotDispatch is inside it.
    """
    app.include_router(router)
    app.add_middleware(HotDispatch, router=router)


class HotDispatch:
    """ASGI middleware that answers the hot routes' common case before FastAPI's routing.

    Between the application's middleware and a route's handler, Starlette and FastAPI pass a
    request through their exception middleware, an exit stack, the router, each included
    router's matching and the route's request/response wrapper: about a tenth of a decision's
    time on the event loop (py-spy). For the hot routes of `router`, this matches the path itself
    and calls the route's fast path directly. It stands inside the service's own middleware
    (request ids, metrics, authentication, the body limit), so those see every request as
    before; it sets `scope["route"]` as the router would, for the metrics' labels.

    The fast path sees the route's own dependencies and its router's. An application with
    dependencies of its own (`FastAPI(dependencies=...)`), or with dependency overrides (tests),
    is not dispatched at all; `include_hot_router` includes the router with none of its own.
    Everything the fast path declines (its module says which) goes on to FastAPI with the body
    it already read handed on, so validation errors and the like are FastAPI's own answers; so
    does a request whose client went away mid-body. A DomainError raised by an endpoint is
    answered by the application's handler for it, as through FastAPI.
    """

    def __init__(self, app: ASGIApp, router: APIRouter) -> None:
        self.app = app
        self.routes: list[tuple[HotRoute, FastPath]] = []
        for route in router.routes:
            if isinstance(route, HotRoute) and (plan := _plan(route)) is not None:
                self.routes.append((route, _fast_path(plan, None)))

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        application = scope.get("app")
        if (
            scope["type"] != "http"
            or scope["method"] != "POST"
            or application is None
            or application.dependency_overrides
            or application.router.dependencies
        ):
            await self.app(scope, receive, send)
            return
        path = get_route_path(scope)
        for route, fast in self.routes:
            match = route.path_regex.match(path)
            if match is None:
                continue
            scope["route"], scope["endpoint"] = route, route.endpoint
            scope["path_params"] = {
                k: route.param_convertors[k].convert(v) for k, v in match.groupdict().items()
            }
            request = Request(scope, receive, send)
            try:
                response = await fast(request)
            except DomainError as exc:
                response = await _handled(application, request, exc)
            if response is None:  # declined: FastAPI answers, with the body if it was read
                body = getattr(request, "_body", None)
                await self.app(scope, receive if body is None else _replay(body, receive), send)
                return
            await response(scope, receive, send)
            return
        await self.app(scope, receive, send)


async def _handled(app: Any, request: Request, exc: DomainError) -> Response:
    """The application's answer to `exc`: its handler for the nearest class, as Starlette looks
    it up."""
    for cls in type(exc).__mro__:
        handler = app.exception_handlers.get(cls)
        if handler is not None:
            response: Response = await handler(request, exc)
            return response
    return domain_problem(exc)


def _replay(body: bytes, receive: Receive) -> Receive:
    """A receive that gives the body already read, then whatever the client sends next
    (its disconnect)."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay


_JSON = JSON.encode()
_JSON_TYPES = {_JSON, b"application/json;charset=utf-8"}


async def _body(request: Request) -> bytes:
    """`await request.body()` without its async generator: the body arrives in one message."""
    chunks = []
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":
            raise ClientDisconnect()
        chunks.append(message.get("body", b""))
        if not message.get("more_body", False):
            break
    body = chunks[0] if len(chunks) == 1 else b"".join(chunks)
    request._body = body  # where Request.body() and stream() find it: FastAPI's handler reads it again
    return body


def hot_post(router: APIRouter, path: str, **kwargs: Any) -> Callable[[F], F]:
    """`@router.post(path, ...)` with a HotRoute."""

    def register(endpoint: F) -> F:
        router.add_api_route(path, endpoint, methods=["POST"], route_class_override=HotRoute, **kwargs)
        return endpoint

    return register
