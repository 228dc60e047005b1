"""ASGI middleware that refuses request bodies over the size limit with a problem+json 413,
before any route reads them.

A body with a Content-Length passes straight through when it is within the limit (the HTTP
server enforces the declared length); a larger one is refused unread. A chunked body is
counted as it arrives and answered with 413 once it passes the limit.
(FastAPI's own `max_body_size` answers in text/plain, outside our error handlers.)
"""

from __future__ import annotations

import json

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import PROBLEM_JSON


class BodySizeLimit:
    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = next((v for k, v in scope["headers"] if k == b"content-length"), None)
        if declared is not None:
            if declared.isdigit() and int(declared) > self.max_bytes:
                await self._refuse(send)
            else:
                await self.app(scope, receive, send)
            return
        received = 0
        too_large = False

        async def counting_receive() -> Message:
            nonlocal received, too_large
            message = await receive()
            received += len(message.get("body", b""))
            if received > self.max_bytes:
                # End the body here; whatever the app answers to the cut body is replaced by 413.
                too_large = True
                return {"type": "http.request", "body": b"", "more_body": False}
            return message

        started = False

        async def guarded_send(message: Message) -> None:
            nonlocal started
            if not too_large or started:
                started = started or message["type"] == "http.response.start"
                await send(message)

        await self.app(scope, counting_receive, guarded_send)
        if too_large and not started:
            await self._refuse(send)

    async def _refuse(self, send: Send) -> None:
        data = json.dumps({
            "type": "/problems/payload-too-large", "title": "Content Too Large", "status": 413,
            "detail": f"The request body is larger than {self.max_bytes:,} bytes (PGS_MAX_BODY_BYTES); "
                      "nothing was read or changed.",
        }).encode()  # fmt: skip
        headers = [(b"content-type", PROBLEM_JSON.encode()), (b"content-length", str(len(data)).encode()),
                   (b"connection", b"close")]  # fmt: skip
        await send({"type": "http.response.start", "status": 413, "headers": headers})
        await send({"type": "http.response.body", "body": data})
