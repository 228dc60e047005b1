"""ASGI middleware around every request: a request id, an access log line, request metrics.

The id is the client's `X-Request-ID` when it sends a sane one (so ids can follow a request
across services), else a new random one; it is returned in the `X-Request-ID` response header
and stamped on every log line written while the request runs.
"""

from __future__ import annotations

import itertools
import logging
import re
import secrets
import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.problems import domain_problem, unexpected_error
from service.api.problems import log as errors_log
from service.errors import database_refusal
from service.observability import context
from service.observability.metrics import observe_request

access_log = logging.getLogger("pgs.access")
_CLIENT_ID = re.compile(rb"^[A-Za-z0-9._:-]{1,64}$")
# A new id is this process's random prefix and a counter: unique across processes and restarts
# like a random one, at a tenth of the cost of secrets.token_hex on every request (profiled).
_PREFIX = secrets.token_hex(4)
_COUNTER = itertools.count()


def new_request_id() -> str:
    return f"{_PREFIX}{next(_COUNTER) & 0xFFFFFFFF:08x}"


class ObserveRequests:
    def __init__(self, app: ASGIApp, *, retry_after: int = 1) -> None:
        self.app = app
        self.retry_after = retry_after  # PGS_RETRY_AFTER_SECONDS, of a database refusal answered here

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        given = next((v for k, v in scope["headers"] if k == b"x-request-id"), None)
        request_id = given.decode() if given is not None and _CLIENT_ID.match(given) else new_request_id()
        token = context.request_id.set(request_id)
        header = (b"x-request-id", request_id.encode())
        status = 0  # no answer yet
        start = time.perf_counter()

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message["headers"] = [*message.get("headers", ()), header]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except Exception as exc:
            if status:  # too late to answer: the server closes the connection (and logs it)
                raise
            # Answered here rather than by Starlette's outermost handler, so the one log line
            # carries the request id, the 500 carries its X-Request-ID, and the server does not
            # log the same error a second time.
            refusal = database_refusal(exc, retry_after=self.retry_after)
            if refusal is not None:
                # A database refusal met outside the routes' handlers (the API-key lookup of the
                # auth middleware, say): the same 503/507 a route would have given, not a 500.
                errors_log.warning("%s %s refused by the database: %s", scope["method"], scope["path"], exc)
                await domain_problem(refusal)(scope, receive, send_with_id)
                return
            errors_log.exception("unhandled error on %s %s", scope["method"], scope["path"])
            await unexpected_error()(scope, receive, send_with_id)
        finally:
            status = status or 500
            seconds = time.perf_counter() - start
            route = scope.get("route")  # set by the router: the template, so ids do not explode labels
            template = getattr(route, "path", None) or "unmatched"
            observe_request(scope["method"], template, status, seconds)
            if access_log.isEnabledFor(logging.INFO):
                self._log(scope, status, seconds)
            context.request_id.reset(token)

    @staticmethod
    def _log(scope: Scope, status: int, seconds: float) -> None:
        method, path, ms = scope["method"], scope["path"], seconds * 1000
        client = scope.get("client") or (None,)
        fields = {"method": method, "path": path, "status": status, "duration_ms": round(ms, 3)}
        fields["client"] = client[0]
        access_log.info("%s %s %d %.1f ms", method, path, status, ms, extra=fields)
