"""Rank's common case, answered before FastAPI's routing: service/api/fast_routes.py's idea, in
Personalizer's error shape.

Profiled at concurrency 16 (the ASGI app called in process), a rank's time outside its own work
was mostly the framework's: the main application's router matching its routes before reaching
the /personalizer mount, the sub-application's exception middleware, exit stack and dependency
resolution, and the standard library's JSON parser on a 5 KB body. `FastRank` (an ASGI middleware
of the main application, inside its own middleware, so request ids, metrics, body limits and
authentication see every request as before) matches the path itself, parses the body with
orjson, validates it with the route's model (`RankRequestBody.model_validate`, as FastAPI does),
finds the owner and calls the route's own function (`rank_answer.serve_rank`), rendering every error
with the route's functions.

It declines, and FastAPI's route answers, whatever is not the common case: another method or
content type, an empty body or one that orjson does not read (FastAPI's parser then gives its
own words, or reads what orjson refuses, such as ``1e999``, which is then refused as a
non-finite feature), and an application with dependency overrides (tests).
tests/personalizer/test_fast_rank.py compares the two doors' answers. Multi-slot rank
(service/personalizer/multislot/routes.py) has the same door, under /v1.1-preview.1 and in the
preview shape (there only with its one `api-version` query, else FastAPI's route answers).
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from fastapi import FastAPI
from fastapi.routing import APIRoute
from pydantic import ValidationError
from sqlalchemy.exc import DBAPIError
from starlette.types import ASGIApp, Receive, Scope, Send

from service.api.asgi import route_path
from service.api.fast_routes import json_body
from service.personalizer.deps import KEY_HEADER, owner_of
from service.personalizer.errors import PersonalizerError
from service.personalizer.multislot.routes import V1_1_PREVIEW_1, serve_multi_slot_rank
from service.personalizer.multislot.schemas import MultiSlotRankRequestBody
from service.personalizer.preview import API_VERSION
from service.personalizer.preview import router as preview_router
from service.personalizer.rank_answer import serve_rank
from service.personalizer.router import (
    RANK_PATH,
    database_error,
    error_response,
    invalid_request,
    unexpected_error,
)
from service.personalizer.schemas import RankRequestBody

_KEY = KEY_HEADER.lower().encode()
MULTI_SLOT_RANK = "/multislot/rank"


@dataclass(frozen=True)
class _Door:
    """One route answered here: its FastAPI route, its body's model, its function, its query."""

    route: APIRoute
    model: type[Any]
    serve: Callable[[Any, str, Any], Awaitable[bytes]]
    query: bytes = b""  # the one query string taken (anything else: FastAPI's route answers)


class FastRank:
    """ASGI middleware: the common case of POST ``{mount}/v1.0/rank`` and of multi-slot rank
    (see the module), else `app`."""

    def __init__(self, app: ASGIApp, personalizer: FastAPI, mount: str) -> None:
        self.app = app
        self.personalizer = personalizer
        routes = {
            r.path: r
            for r in (*personalizer.routes, *preview_router.routes)  # the preview's: an included router's
            if isinstance(r, APIRoute) and "POST" in (r.methods or ())
        }
        multi_slot = f"{V1_1_PREVIEW_1}{MULTI_SLOT_RANK}"
        self.doors = {
            # the functions looked up when called (a test may replace them in this module)
            mount + RANK_PATH: _Door(routes[RANK_PATH], RankRequestBody, lambda *a: serve_rank(*a)),
            mount + multi_slot: _Door(
                routes[multi_slot], MultiSlotRankRequestBody, lambda *a: serve_multi_slot_rank(*a)
            ),
            mount + MULTI_SLOT_RANK: _Door(
                routes[MULTI_SLOT_RANK], MultiSlotRankRequestBody, lambda *a: serve_multi_slot_rank(*a),
                f"api-version={API_VERSION}".encode(),
            ),
        }  # fmt: skip

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        door = self.doors.get(route_path(scope)) if scope["type"] == "http" else None
        if (
            door is None
            or scope["method"] != "POST"
            or scope.get("query_string", b"") != door.query
            or self.personalizer.dependency_overrides
        ):
            await self.app(scope, receive, send)
            return
        data = await json_body(self.app, scope, receive, send)
        if data is None:  # FastAPI's route answers it (service.api.fast_routes.json_body says when)
            return
        scope["route"] = door.route  # as the router sets it (the metrics' route label)
        try:
            answer = await self._answer(door, data, self._header(scope, _KEY))
        except PersonalizerError as exc:
            await error_response(exc)(scope, receive, send)
            return
        await send({"type": "http.response.start", "status": 201, "headers": [
            (b"content-type", b"application/json"), (b"content-length", str(len(answer)).encode()),
        ]})  # fmt: skip
        await send({"type": "http.response.body", "body": answer})

    @staticmethod
    def _header(scope: Scope, name: bytes) -> bytes | None:
        """The first value of a header, as Starlette's `Headers.get` reads it."""
        return next((v for k, v in scope["headers"] if k == name), None)

    async def _answer(self, door: _Door, data: Any, key: bytes | None) -> bytes:
        """The answer's body; every error as the route's exception handlers render it."""
        state = self.personalizer.state
        try:
            body = door.model.model_validate(data, from_attributes=True)  # FastAPI's own call
        except ValidationError as exc:
            raise invalid_request([{**e, "loc": ("body", *e["loc"])} for e in exc.errors()]) from None
        try:
            owner = await owner_of(state, None if key is None else key.decode("latin-1"))
            return await door.serve(state.personalizer, owner, body)
        except PersonalizerError:
            raise
        except DBAPIError as exc:
            raise database_error(exc, state.settings) from None
        except Exception as exc:
            raise unexpected_error(exc) from None
