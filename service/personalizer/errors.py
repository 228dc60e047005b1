"""Errors in Personalizer's shape: `{"error": {"code": ..., "message": ...}}` with its codes."""

from __future__ import annotations

from typing import Any

BAD_REQUEST = "BadRequest"
NOT_FOUND = "ResourceNotFound"
UNAUTHORIZED = "Unauthorized"
INTERNAL = "InternalServerError"


class PersonalizerError(Exception):
    """An error a client caused (or the service's), rendered as Personalizer renders it."""

    def __init__(
        self, status: int, code: str, message: str, target: str | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:  # fmt: skip
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.target = target
        self.headers = headers  # e.g. Retry-After of a 503

    def body(self) -> dict[str, Any]:
        error: dict[str, Any] = {"code": self.code, "message": self.message}
        if self.target is not None:
            error["target"] = self.target
        return {"error": error}


def bad_request(message: str, target: str | None = None) -> PersonalizerError:
    return PersonalizerError(400, BAD_REQUEST, message, target)


def not_found(message: str) -> PersonalizerError:
    return PersonalizerError(404, NOT_FOUND, message)
