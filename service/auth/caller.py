"""The caller of a request: the API key it presented, or nobody when authentication is disabled."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Request

from service.errors import Unauthorized


@dataclass(frozen=True, slots=True)
class Caller:
    """`key_id` is the caller's API key, or None with `PGS_AUTH=disabled`.

    With a key, the caller sees and changes only what that key created; anything else is
    reported as not found (404), so that existence does not leak. Without authentication the
    service has one user, who owns everything.
    """

    key_id: str | None

    def owns(self, owner_id: str | None) -> bool:
        return self.key_id is None or owner_id == self.key_id

    def where(self, owner_column: Any) -> list[Any]:
        """The WHERE clause that limits a query to the caller's rows (none without a key)."""
        return [] if self.key_id is None else [owner_column == self.key_id]


ANONYMOUS = Caller(key_id=None)
NEEDS_KEY = (
    "This request needs an API key: send `Authorization: Bearer <key>`. "
    "An operator makes keys with `pgs keys create NAME`."
)
STATE_KEY = "caller"  # where the authentication middleware leaves the Caller, in the ASGI scope's state


def caller_of(request: Request) -> Caller:
    """The Caller the authentication middleware found; ANONYMOUS only when authentication is off.

    Fails closed: with `PGS_AUTH=required`, a request that reached a route without passing the
    middleware (a path it did not recognise as `/v1`, say) is refused, never treated as ANONYMOUS,
    who owns everything.
    """
    caller: Caller | None = request.scope.get("state", {}).get(STATE_KEY)
    if caller is not None:
        return caller
    if request.app.state.settings.auth == "required":
        raise Unauthorized(NEEDS_KEY)
    return ANONYMOUS


CallerDep = Annotated[Caller, Depends(caller_of)]
