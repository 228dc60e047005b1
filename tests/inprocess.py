"""A client that calls an ASGI app in process with one hop into the app's event loop per request.

Starlette's TestClient runs the app in an event loop on a thread of its own (its portal) and crosses
into that thread about eight times per request (two events, a memory stream, a cancel scope, the
app's task, the wait for its answer, each chunk of the body, the end). On this suite those
crossings cost as much as most routes themselves: 0.7-1.3 ms of CPU and 1-2.7 ms of wall time per
request, measured against this client on the same warm app (rank, decision, /healthz, GET policy).
InProcessClient is an httpx.Client whose transport makes one `portal.call` per request: the whole
ASGI exchange (request body in, response start and body out) runs inside the loop, written against
the ASGI spec alone.

The app, its loop and its lifespan stay a TestClient's (entered, so the lifespan runs until it is
left); only the requests take the shorter way. The scope is the one TestClient builds (client
`testclient:50000`, the lifespan's `state`), the body arrives whole in one message, an exception of
the app is raised in the test, and the response is read in full before the call returns, as a
TestClient's `get` and `post` do. Streaming a response as it is produced is what it does not do: a
test that reads an endless stream uses a TestClient or a real server.
"""

from __future__ import annotations

from typing import Any

import anyio
import httpx
from anyio.from_thread import BlockingPortal
from starlette.testclient import TestClient
from starlette.types import ASGIApp, Message

DEFAULT_PORTS = {"http": 80, "https": 443}


class PortalTransport(httpx.BaseTransport):
    """httpx's transport for an app running in `portal`'s event loop: one call into it per request."""

    def __init__(self, app: ASGIApp, portal: BlockingPortal, state: dict[str, Any]) -> None:
        self.app, self.portal, self.state = app, portal, state

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        body = request.read()  # here, so that a body given as an iterator is read in this thread
        status, headers, content = self.portal.call(self._exchange, request, body)
        return httpx.Response(status, headers=headers, content=content, request=request)

    async def _exchange(
        self, request: httpx.Request, body: bytes
    ) -> tuple[int, list[tuple[str, str]], bytes]:
        url = request.url
        scope = {
            "type": "http",
            "asgi": {"version": "3.0"},
            "http_version": "1.1",
            "method": request.method,
            "scheme": url.scheme,
            "path": url.path,
            "raw_path": url.raw_path.split(b"?", 1)[0],
            "root_path": "",
            "query_string": url.query,
            "headers": [(key.lower(), value) for key, value in request.headers.raw],
            "client": ("testclient", 50000),
            "server": (url.host, url.port or DEFAULT_PORTS[url.scheme]),
            "state": self.state.copy(),
        }
        body_sent = False
        answered = anyio.Event()
        start: Message | None = None
        chunks: list[bytes] = []

        async def receive() -> Message:
            nonlocal body_sent
            if not body_sent:
                body_sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            await answered.wait()  # the client stays connected until the response is complete
            return {"type": "http.disconnect"}

        async def send(message: Message) -> None:
            nonlocal start
            if message["type"] == "http.response.start":
                start = message
            elif message["type"] == "http.response.body":
                chunks.append(message.get("body", b""))
                if not message.get("more_body", False):
                    answered.set()

        try:
            await self.app(scope, receive, send)
        finally:
            answered.set()
        if start is None:
            raise AssertionError("the app returned without sending a response")
        headers = [(key.decode(), value.decode()) for key, value in start.get("headers", [])]
        return start["status"], headers, b"" if request.method == "HEAD" else b"".join(chunks)


class InProcessClient(httpx.Client):
    """Requests to the app of an entered TestClient (its lifespan running), one loop call each.

    Like a TestClient: base URL http://testserver, user-agent testclient, redirects followed,
    `app` (the app it was given) and `portal` (to run a coroutine in the app's loop)."""

    def __init__(self, lifespan: TestClient) -> None:
        assert lifespan.portal is not None, "enter the TestClient first: its lifespan runs the app"
        super().__init__(
            base_url="http://testserver",
            headers={"user-agent": "testclient"},
            follow_redirects=True,
            transport=PortalTransport(lifespan.app, lifespan.portal, lifespan.app_state),
        )
        self.app = lifespan.app
        self.portal = lifespan.portal
