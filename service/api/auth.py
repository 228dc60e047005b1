"""ASGI middleware that authenticates every `/v1` request by its API key (`PGS_AUTH=required`).

It runs before routing and body parsing, so a request without a live key gets 401 before
anything is read or changed, whichever route it was for. The Caller it finds is left in the
request's scope state for the routes (`service.auth.caller.caller_of`).
"""

from __future__ import annotations

import anyio.to_thread
from starlette.types import ASGIApp, Receive, Scope, Send

from service.api.asgi import route_path
from service.api.problems import domain_problem
from service.auth.caller import NEEDS_KEY, STATE_KEY, Caller
from service.auth.keys import KeyLookup
from service.errors import Unauthorized

PROTECTED_PREFIX = "/v1/"


def _protected(scope: Scope) -> bool:
    """Whether the router would take this request to a `/v1` route.

    The router matches the path with the ASGI `root_path` (`uvicorn --root-path`, a proxy's
    prefix) taken off (`route_path`), so that is the path to test; the raw path too, to be safe
    either way.
    """
    return route_path(scope).startswith(PROTECTED_PREFIX) or scope["path"].startswith(PROTECTED_PREFIX)


class ApiKeyAuth:
    def __init__(self, app: ASGIApp, lookup: KeyLookup) -> None:
        self.app = app
        self.lookup = lookup
        # SQLite answers a primary-key read in microseconds from the page cache: cheaper inline
        # than a thread hop. A PostgreSQL round trip would stall the event loop; it goes to a thread.
        self.inline = lookup.engine.dialect.name == "sqlite"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not _protected(scope):
            await self.app(scope, receive, send)
            return
        header = next((v for k, v in scope["headers"] if k == b"authorization"), None)
        if header is None:
            await self._refuse(scope, receive, send, NEEDS_KEY)
            return
        scheme, _, token = header.decode("latin-1").partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            await self._refuse(scope, receive, send, "The Authorization header must be `Bearer <key>`.")
            return
        token = token.strip()
        if self.inline:
            key_id = self.lookup.key_id_for(token)
        else:
            key_id = await anyio.to_thread.run_sync(self.lookup.key_id_for, token)
        if key_id is None:
            await self._refuse(scope, receive, send, "This API key is unknown, mistyped or revoked.")
            return
        scope.setdefault("state", {})[STATE_KEY] = Caller(key_id=key_id)
        await self.app(scope, receive, send)

    @staticmethod
    async def _refuse(scope: Scope, receive: Receive, send: Send, detail: str) -> None:
        await domain_problem(Unauthorized(detail))(scope, receive, send)
