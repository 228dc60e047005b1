"""Domain errors: what code below the HTTP layer raises when a client caused an error or can act on it.

It imports no web framework, so the worker processes can raise and log these without loading
FastAPI; `service.problems` turns them (and every other error) into RFC 9457 problem+json.
"""

from __future__ import annotations

from http import HTTPStatus
from typing import Any

PROBLEM_JSON = "application/problem+json"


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


def problem_body(
    status: int, detail: str, *, slug: str | None = None, errors: list[dict[str, Any]] | None = None
) -> dict[str, Any]:
    """The RFC 9457 object: type, title, status, detail, and the field errors when there are any."""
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
