"""The caller of a request: the API key it presented, or nobody when authentication is disabled."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.auth.identity import ANONYMOUS, Caller
from service.errors import Unauthorized

__all__ = ["ANONYMOUS", "NEEDS_KEY", "STATE_KEY", "Caller", "CallerDep", "caller_of"]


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
