"""Every error as RFC 9457 problem+json: the one place that renders them, for FastAPI's handlers
and for the fast path of the hot routes alike (`service.api.fast_routes`).

Domain errors (`service.errors`) carry their status, detail and field errors; request validation
errors are pydantic's error dicts, turned into the same field-error shape here whichever path
validated the body.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from typing import Any

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from sqlalchemy.exc import DBAPIError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

from service.errors import PROBLEM_JSON, DomainError, database_refusal, problem_body

log = logging.getLogger("service.errors")


def problem(
    status: int,
    detail: str,
    *,
    slug: str | None = None,
    errors: list[dict[str, Any]] | None = None,
    headers: Mapping[str, str] | None = None,
) -> Response:
    """A problem+json response (type, title, status, detail, and field errors when any)."""
    body = orjson.dumps(problem_body(status, detail, slug=slug, errors=errors))
    return Response(body, status_code=status, media_type=PROBLEM_JSON, headers=headers)


def domain_problem(exc: DomainError) -> Response:
    return problem(exc.status, exc.detail, slug=exc.slug, errors=exc.errors, headers=exc.headers)


def field_errors(errors: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """pydantic's error dicts (`loc` starting with where: body, path, query) as our field errors."""
    out = []
    for err in errors:
        loc = [str(p) for p in err.get("loc", ())]
        out.append(
            {
                "loc": loc,
                "pointer": "/" + "/".join(loc[1:]) if loc[:1] == ["body"] else None,
                "message": err.get("msg", ""),
                "type": err.get("type", ""),
            }
        )
    return out


def validation_problem(errors: Iterable[Mapping[str, Any]]) -> Response:
    """400 for a body that is not JSON, else 422, naming the first field at fault."""
    fields = field_errors(errors)
    if any(e["type"] == "json_invalid" for e in fields):
        return problem(400, "The request body is not valid JSON.", slug="malformed-json", errors=fields)
    first = fields[0]
    where = ".".join(first["loc"][1:]) or first["loc"][0] if first["loc"] else "request"
    more = f" (and {len(fields) - 1} more)" if len(fields) > 1 else ""
    return problem(422, f"{where}: {first['message']}{more}", slug="validation-error", errors=fields)


def unexpected_error() -> Response:
    return problem(
        500,
        "The server failed to handle this request; the error is in its log. "
        "Nothing was changed unless the response said so.",
    )


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(DomainError)
    async def _domain(_request: Request, exc: DomainError) -> Response:
        return domain_problem(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(_request: Request, exc: RequestValidationError) -> Response:
        return validation_problem(exc.errors())

    async def _database(request: Request, exc: Exception) -> Response:
        # The ORM routes' door for the database errors the writer maps the same way
        # (service.errors.database_refusal), and for the pool's timeout (no connection free within
        # PGS_DATABASE_TIMEOUT_SECONDS). Any other is a bug: on to the one place that logs and
        # answers those (ObserveRequests, or the handler of Exception below).
        refusal = database_refusal(exc, retry_after=request.app.state.settings.retry_after_seconds)
        if refusal is None:
            raise exc
        cause = getattr(exc, "orig", None) or exc
        log.warning("%s %s refused by the database: %s", request.method, request.url.path, cause)
        return domain_problem(refusal)

    app.add_exception_handler(DBAPIError, _database)
    app.add_exception_handler(PoolTimeout, _database)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        detail = str(exc.detail)
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"There is no route {request.url.path}; see /docs for the API."
        elif exc.status_code == 405:
            detail = f"{request.method} is not allowed on {request.url.path}."
        return problem(exc.status_code, detail, headers=exc.headers)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> Response:
        # Only for an app without ObserveRequests (which answers these itself, see there).
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return unexpected_error()
