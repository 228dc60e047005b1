"""ASGI middleware: `Idempotency-Key` on any POST under /v1, with no code in the routes.

A keyed request is fingerprinted (method, path, query, and the body: as a JSON value when it is
JSON, so key order and spacing do not matter), then its key is claimed for the caller (the API
key, or the one user without authentication) in a transaction of its own:

* new (or expired) key: the request runs, its attempt's `Fence` in `current_fence` so that the
  write paths mark the key applied in the transaction of the write (service.idempotency.fence);
  the answer is stored before its last byte is sent, so a client that read an answer can always
  read it again. A 5xx, 408 or 429 answer is not kept (nothing was applied: the key is released);
* answered key, same fingerprint: the stored answer again, with `Idempotent-Replayed: true`;
* another fingerprint: 422, nothing runs;
* in flight elsewhere: the retry waits for the first attempt (polling, up to
  PGS_IDEMPOTENCY_WAIT_SECONDS) and then replays its answer; only past that wait, 409 with
  Retry-After. A live attempt renews its hold on the key every third of that time, however long
  it runs (a slow write on a loaded machine is not taken over). An attempt whose hold ran out (its
  process died, or stalled for the whole hold) and that wrote nothing is taken over by the retry
  (its own write, if it still comes, is fenced off); one whose write committed but whose answer was
  lost (the process died in between) answers 409 saying so.

It sits inside the authentication (it needs the caller) and the body limit, outside the fast
routes (they get it too). Unkeyed requests cost it one pass over the header names (about a
microsecond, measured in process; a request's own work is some hundreds).
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import re
import time
from collections.abc import Iterable
from datetime import timedelta

import anyio.to_thread
import orjson
from sqlalchemy import Engine
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.asgi import read_body, replay_body, route_path
from service.api.problems import domain_problem
from service.auth.caller import STATE_KEY
from service.errors import Conflict, DomainError, InvalidInput
from service.idempotency import store
from service.idempotency.fence import Fence, current_fence

log = logging.getLogger("service.idempotency")
METHODS = frozenset({"POST"})
PREFIX = "/v1/"
HEADER = b"idempotency-key"
KEY = re.compile(rb"[\x20-\x7e]{1,255}")  # printable ASCII
NOT_KEPT = frozenset({408, 429})  # and every 5xx: the key is released, a retry runs again
REPLAYED = (b"idempotent-replayed", b"true")
POLL_SECONDS = (0.005, 0.01, 0.02, 0.05, 0.1)  # a retry's waits between looks at the key, then the last


class Idempotency:
    def __init__(self, app: ASGIApp, *, engine: Engine, ttl_hours: float, wait_seconds: float) -> None:
        self.app = app
        self.engine = engine
        self.ttl = timedelta(hours=ttl_hours)
        self.wait = wait_seconds  # PGS_IDEMPOTENCY_WAIT_SECONDS: a retry's wait, an attempt's lease
        self.lease = timedelta(seconds=wait_seconds)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        # An unkeyed request (almost all of them) costs one pass over the header names, building
        # nothing: a list of the keys given, built for every request, doubled this middleware's cost.
        if scope["type"] != "http" or scope["method"] not in METHODS or not _keyed(scope["headers"]):
            await self.app(scope, receive, send)
            return
        given = [v for k, v in scope["headers"] if k == HEADER]
        if not route_path(scope).startswith(PREFIX):
            await self.app(scope, receive, send)
            return
        key = given[0].strip()
        if len(given) > 1 or not KEY.fullmatch(key):
            await domain_problem(_bad_key(len(given)))(scope, receive, send)
            return
        body = await read_body(receive)
        if body is None:  # the client went away mid-body: nothing to claim; the app answers that
            await self.app(scope, replay_body(b"", receive, disconnected=True), send)
            return
        caller = scope.get("state", {}).get(STATE_KEY)
        owner = (caller.key_id if caller is not None else None) or ""
        request = f"{scope['method']} {route_path(scope)}"
        digest = fingerprint(scope["method"], route_path(scope), scope.get("query_string", b""), body)
        claimed = await self._claim(owner, key.decode(), digest, request)
        if isinstance(claimed, DomainError):
            await domain_problem(claimed)(scope, receive, send)
        elif isinstance(claimed, store.Answered):
            await send({"type": "http.response.start", "status": claimed.status,
                        "headers": [*claimed.headers, REPLAYED]})  # fmt: skip
            await send({"type": "http.response.body", "body": claimed.body})
        else:
            await self._run(claimed.fence, scope, replay_body(body, receive), send)

    async def _claim(
        self, owner: str, key: str, fingerprint: str, request: str
    ) -> store.Claimed | store.Answered | DomainError:
        """The key's state for this request, after waiting (bounded) for an attempt in flight."""
        deadline, attempt = time.monotonic() + self.wait, 0
        while True:
            claimed = await anyio.to_thread.run_sync(
                lambda: store.claim(
                    self.engine, owner=owner, key=key, fingerprint=fingerprint, request=request, ttl=self.ttl,
                    lease=self.lease,
                )
            )  # fmt: skip
            if isinstance(claimed, store.Mismatch):
                return InvalidInput(
                    f"This Idempotency-Key was used for another request ({claimed.request}, or another "
                    "body); nothing was done. Use a new key for a new request.",
                    errors=[{"loc": ["header", "Idempotency-Key"], "pointer": None,
                             "message": "reused with another request", "type": "idempotency_key_reused"}],
                )  # fmt: skip
            if not isinstance(claimed, store.InFlight):
                return claimed
            if claimed.applied and claimed.lease_over:
                return Conflict(
                    "The first request with this Idempotency-Key was applied, but the server stopped "
                    "before it could keep the answer; it cannot be sent again. Read the resource to see it."
                )
            if time.monotonic() >= deadline:
                return Conflict(
                    f"The first request with this Idempotency-Key is still in flight after {self.wait:g} s "
                    "(PGS_IDEMPOTENCY_WAIT_SECONDS); try again later to read its answer.",
                    headers={"Retry-After": str(max(1, round(self.wait)))},
                )
            await asyncio.sleep(POLL_SECONDS[min(attempt, len(POLL_SECONDS) - 1)])
            attempt += 1

    async def _run(self, fence: Fence, scope: Scope, receive: Receive, send: Send) -> None:
        status, headers, chunks, settled = 0, [], [], False

        async def keep(message: Message) -> None:
            nonlocal status, headers, settled
            if message["type"] == "http.response.start":
                status, headers = message["status"], list(message.get("headers", ()))
            elif message["type"] == "http.response.body" and not settled:
                chunks.append(message.get("body", b""))
                if not message.get("more_body", False):
                    settled = True
                    await self._settle(fence, status, headers, b"".join(chunks))
            await send(message)  # after a disconnect the server drops it; the answer is kept anyway

        token = current_fence.set(fence)
        holding = asyncio.create_task(self._hold(fence))
        try:
            await self.app(scope, receive, keep)
        finally:
            holding.cancel()
            current_fence.reset(token)
            if not settled:  # the app raised: no answer to keep
                await self._release(fence)

    async def _hold(self, fence: Fence) -> None:
        """While the attempt runs: renew its hold on the key, so that only a dead one is taken over."""
        while True:
            await asyncio.sleep(self.wait / 3)
            try:
                if not await anyio.to_thread.run_sync(store.renew, self.engine, fence, self.lease):
                    return  # answered, or taken over: nothing left to hold
            except Exception as exc:  # the database is away: the next renewal may get through
                log.warning("Idempotency-Key %r: its hold could not be renewed (%s)", fence.key, exc)

    async def _settle(self, fence: Fence, status: int, headers: store.Headers, body: bytes) -> None:
        if status >= 500 or status in NOT_KEPT:
            await self._release(fence)
            return
        try:
            await anyio.to_thread.run_sync(store.store_answer, self.engine, fence, status, headers, body)
        except Exception:
            # The answer still goes out; the key stays in flight (applied: a retry gets 409 after the lease).
            log.exception("the answer of Idempotency-Key %r could not be kept", fence.key)

    async def _release(self, fence: Fence) -> None:
        try:
            await anyio.to_thread.run_sync(store.release, self.engine, fence)
        except Exception:
            log.exception("Idempotency-Key %r could not be released", fence.key)


def _keyed(headers: Iterable[tuple[bytes, bytes]]) -> bool:
    for name, _ in headers:  # noqa: SIM110 (a loop: any() over a generator costs twice as much here)
        if name == HEADER:
            return True
    return False


def _bad_key(count: int) -> DomainError:
    message = (
        "send one Idempotency-Key header, not several"
        if count > 1
        else "must be 1 to 255 printable ASCII characters (a UUID is a good key)"
    )
    return DomainError(
        f"Idempotency-Key: {message}; nothing was done.",
        errors=[{"loc": ["header", "Idempotency-Key"], "pointer": None, "message": message,
                 "type": "idempotency_key"}],
    )  # fmt: skip


def fingerprint(method: str, path: str, query: bytes, body: bytes) -> str:
    """What makes two requests "the same": method, path, query, and the body (as a JSON value)."""
    try:
        canonical = orjson.dumps(orjson.loads(body), option=orjson.OPT_SORT_KEYS) if body else body
    except orjson.JSONDecodeError:
        canonical = body
    digest = hashlib.sha256()
    for part in (method.encode(), path.encode(), query, canonical):
        digest.update(len(part).to_bytes(8, "big"))
        digest.update(part)
    return digest.hexdigest()
