"""Small pieces of the ASGI spec the service's middleware needs, written against the spec itself."""

from __future__ import annotations

from starlette.types import Message, Receive, Scope


def route_path(scope: Scope) -> str:
    """The path the router matches: `path` with the ASGI `root_path` taken off when it starts with it.

    A proxy's prefix or `uvicorn --root-path /api` puts `/api` in `root_path`, and with Starlette's
    convention the full path (`/api/v1/...`) in `path`. This is the rule Starlette's router
    applies (so what a middleware tests is what a route will see); it is the ASGI spec's, not a
    private function of Starlette's.
    """
    path: str = scope["path"]
    root: str = scope.get("root_path", "")
    if not root or not path.startswith(root):
        return path
    if path == root:
        return ""
    return path[len(root) :] if path[len(root)] == "/" else path  # "/apix" is not under "/api"


async def read_body(receive: Receive) -> bytes | None:
    """The whole body, or None if the client disconnected before sending it."""
    chunks = []
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            return None
        chunks.append(message.get("body", b""))
        if not message.get("more_body", False):
            return chunks[0] if len(chunks) == 1 else b"".join(chunks)


def replay_body(body: bytes, receive: Receive, *, disconnected: bool = False) -> Receive:
    """A receive that gives the body already read (or the disconnect), then what the client sends next."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            if disconnected:
                return {"type": "http.disconnect"}
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay
