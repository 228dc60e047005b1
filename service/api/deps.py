"""Typed FastAPI dependencies shared by the routers (a package's own live in its `deps.py`)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Path, Query, Request
from sqlalchemy.orm import Session

from service.config import Settings
from service.idempotency.fence import current_fence
from service.idempotency.store import hold_in_session
from service.schemas import ID_PATTERN


def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def get_session(request: Request) -> Iterator[Session]:
    """A session in one transaction, committed when the route returns without error.

    Used with `scope="function"` (SessionDep): the commit runs before the response is sent, so a
    commit the database refuses (full, locked) is answered as such, never after a 2xx already went
    out for a change that was rolled back (FastAPI's default for a dependency with yield ends it
    after the response).

    A request with an Idempotency-Key marks its key applied in this transaction, so that the key
    and the write commit together (service.idempotency.fence); a route that raised commits neither."""
    with request.app.state.sessionmaker() as session, session.begin():
        yield session
        fence = current_fence.get()
        if fence is not None:
            hold_in_session(session, fence)


class PageParams:
    def __init__(
        self,
        request: Request,
        limit: Annotated[int, Query(ge=1, le=10_000)] = 20,
        offset: Annotated[int, Query(ge=0, le=10_000_000)] = 0,
    ) -> None:
        cap = request.app.state.settings.max_page_size
        self.limit = min(limit, cap)
        self.offset = offset


SettingsDep = Annotated[Settings, Depends(get_settings)]
SessionDep = Annotated[Session, Depends(get_session, scope="function")]
PageDep = Annotated[PageParams, Depends()]
PolicyId = Annotated[str, Path(pattern=ID_PATTERN, description="A policy id.")]
