"""Domain errors, and the one place that turns every error into RFC 9457 problem+json.

Code below the HTTP layer raises a `DomainError` subclass; it never builds a response.
"""

from __future__ import annotations

import logging
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

PROBLEM_JSON = "application/problem+json"
log = logging.getLogger("service.errors")


class DomainError(Exception):
    """An error a client caused or can act on. Subclasses fix the status and the type."""

    status: int = 400
    slug: str = "bad-request"

    def __init__(
        self,
        detail: str,
        *,
        errors: list[dict[str, Any]] | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.detail = detail
        self.errors = errors
        self.headers = headers


class Unauthorized(DomainError):
    """401, with the `WWW-Authenticate: Bearer` challenge RFC 9110 asks of it."""

    status, slug = 401, "unauthorized"

    def __init__(self, detail: str) -> None:
        super().__init__(detail, headers={"WWW-Authenticate": "Bearer"})


class NotFound(DomainError):
    status, slug = 404, "not-found"


class Conflict(DomainError):
    status, slug = 409, "conflict"


class PreconditionFailed(DomainError):
    status, slug = 412, "precondition-failed"


class PreconditionRequired(DomainError):
    status, slug = 428, "precondition-required"


class InvalidInput(DomainError):
    status, slug = 422, "invalid-input"


class PayloadTooLarge(DomainError):
    status, slug = 413, "payload-too-large"


class TooManyRequests(DomainError):
    status, slug = 429, "too-many-requests"


class Unavailable(DomainError):
    status, slug = 503, "unavailable"


def problem(
    status: int,
    detail: str,
    *,
    slug: str | None = None,
    errors: list[dict[str, Any]] | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    """A problem+json response (type, title, status, detail, and field errors when any)."""
    body = problem_body(status, detail, slug=slug, errors=errors)
    return JSONResponse(jsonable_encoder(body), status_code=status, media_type=PROBLEM_JSON, headers=headers)


def problem_body(
    status: int, detail: str, *, slug: str | None = None, errors: list[dict[str, Any]] | None = None
) -> dict[str, Any]:
    """The RFC 9457 object itself, for answers that are not a response of their own (an event)."""
    title = HTTPStatus(status).phrase
    body: dict[str, Any] = {
        "type": f"/problems/{slug or title.lower().replace(' ', '-')}",
        "title": title,
        "status": status,
        "detail": detail,
    }
    if errors:
        body["errors"] = errors
    return body


def _field_errors(exc: RequestValidationError) -> list[dict[str, Any]]:
    out = []
    for err in exc.errors():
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


def _validation_detail(errors: list[dict[str, Any]]) -> str:
    if any(e["type"] == "json_invalid" for e in errors):
        return "The request body is not valid JSON."
    first = errors[0]
    where = ".".join(first["loc"][1:]) or first["loc"][0] if first["loc"] else "request"
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"{where}: {first['message']}{more}"


def domain_problem(exc: DomainError) -> JSONResponse:
    return problem(exc.status, exc.detail, slug=exc.slug, errors=exc.errors, headers=exc.headers)


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(DomainError)
    async def _domain(_request: Request, exc: DomainError) -> JSONResponse:
        return domain_problem(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(_request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = _field_errors(exc)
        slug = "malformed-json" if any(e["type"] == "json_invalid" for e in errors) else "validation-error"
        status = 400 if slug == "malformed-json" else 422
        return problem(status, _validation_detail(errors), slug=slug, errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = str(exc.detail)
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"There is no route {request.url.path}; see /docs for the API."
        elif exc.status_code == 405:
            detail = f"{request.method} is not allowed on {request.url.path}."
        return problem(exc.status_code, detail, headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        # Only for an app without ObserveRequests (which answers these itself, see there).
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return unexpected_error()


def unexpected_error() -> JSONResponse:
    return problem(
        500,
        "The server failed to handle this request; the error is in its log. "
        "Nothing was changed unless the response said so.",
    )
