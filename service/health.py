"""Liveness and readiness probes."""

from __future__ import annotations

from fastapi import APIRouter, Request
from pydantic import BaseModel
from sqlalchemy import text

from service.errors import Unavailable
from service.migrate import current_revision, head_revision

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: str


class Ready(BaseModel):
    status: str
    database: str
    schema_revision: str | None


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Ready,
    summary="Readiness: database reachable, schema at head",
    responses={503: {"description": "Not ready; the detail says why"}},
)
def readyz(request: Request) -> Ready:
    engine = request.app.state.engine
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        revision = current_revision(engine)
    except Exception as exc:
        raise Unavailable(f"The database is not reachable: {type(exc).__name__}") from exc
    head = head_revision(request.app.state.settings.database_url)
    if revision != head:
        raise Unavailable(f"The schema is at {revision}, not at {head}; run `pgs migrate`.")
    return Ready(status="ready", database=engine.dialect.name, schema_revision=revision)
