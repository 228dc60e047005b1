"""The OpenAPI schema as clients generate code from it: stable operation ids, one `Problem` type.

* Operation ids are `<tag>-<function>` (`policies-create_decision`), the full-stack FastAPI
  template's scheme, instead of FastAPI's default that spells out path and method
  (`create_decision_v1_policies__policy_id__decisions_post`), which becomes a generated
  client's method name.
* Every 4xx/5xx response is `application/problem+json` with the schema `Problem` (RFC 9457
  fields, plus `errors` for validation), one component referenced by all of them; FastAPI's own
  `HTTPValidationError` (a shape this service never answers with) is replaced by it.
* With the bearer scheme documented on every `/v1` operation, and its 401, the docs page has an
  Authorize button that sends the key.
* Every `/v1` POST documents the `Idempotency-Key` header (service.idempotency.middleware), and the
  400 of a malformed one.
* Every `/v1` operation documents 503 (try again after `Retry-After`: the writer is over
  PGS_MAX_PENDING_WRITES, or the database is busy), and every one that writes documents 507 (the
  database is full), so that generated clients know both.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.routing import APIRoute

from service.schemas import Problem

PROBLEM_REF = {"$ref": "#/components/schemas/Problem"}
FASTAPI_VALIDATION_SCHEMAS = ("HTTPValidationError", "ValidationError")
WRITE_METHODS = frozenset({"post", "put", "patch", "delete"})
RETRY_AFTER = {"description": "Seconds to wait before trying again", "schema": {"type": "integer"}}
UNAVAILABLE = {
    "description": "Try again after `Retry-After`: too many writes waiting, or the database is busy",
    "headers": {"Retry-After": RETRY_AFTER},
}
INSUFFICIENT_STORAGE = {"description": "The database is full; nothing was changed"}
IDEMPOTENCY_KEY = {
    "name": "Idempotency-Key",
    "in": "header",
    "required": False,
    "schema": {"type": "string", "minLength": 1, "maxLength": 255, "pattern": "^[\\x20-\\x7e]+$"},
    "description": "Makes the request safe to retry: the same key and body get the first answer again "
    "(with `Idempotent-Replayed: true`), nothing applied twice; another body, 422. Kept "
    "PGS_IDEMPOTENCY_TTL_HOURS (24 h), per API key.",
}
BAD_KEY = {"description": "A malformed Idempotency-Key header (empty, over 255 characters, or sent twice)"}
UNAUTHORIZED_EXAMPLE = {
    "type": "/problems/unauthorized",
    "title": "Unauthorized",
    "status": 401,
    "detail": "This API key is unknown, mistyped or revoked.",
}


def operation_id(route: APIRoute) -> str:
    """`<first tag>-<endpoint name>`: unique because endpoint names are unique within a tag."""
    return f"{route.tags[0]}-{route.name}" if route.tags else route.name


def describe(app: FastAPI, *, auth_required: bool) -> None:
    """Make `app.openapi()` return the schema described in this module (built once, then kept)."""
    base_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = _finish(base_openapi(), auth_required=auth_required)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def _finish(schema: dict[str, Any], *, auth_required: bool) -> dict[str, Any]:
    components = schema.setdefault("components", {})
    schemas = components.setdefault("schemas", {})
    for name in FASTAPI_VALIDATION_SCHEMAS:
        schemas.pop(name, None)
    problem = Problem.model_json_schema(ref_template="#/components/schemas/{model}")
    schemas.update(problem.pop("$defs", {}))
    schemas["Problem"] = problem
    note = "required on this server" if auth_required else "not required on this server (PGS_AUTH=disabled)"
    components["securitySchemes"] = {
        "apiKey": {
            "type": "http",
            "scheme": "bearer",
            "description": f"An API key from `pgs keys create NAME`: {note}.",
        }
    }
    for path, operations in schema["paths"].items():
        for method, operation in operations.items():
            responses = operation.setdefault("responses", {})
            if path.startswith("/v1/"):
                operation["security"] = [{"apiKey": []}]
                responses["401"] = {
                    "description": "No API key, or one that is unknown or revoked",
                    "content": {"application/problem+json": {"example": UNAUTHORIZED_EXAMPLE}},
                }
                responses.setdefault("503", dict(UNAVAILABLE))
                if method in WRITE_METHODS:
                    responses.setdefault("507", dict(INSUFFICIENT_STORAGE))
                if method == "post":
                    operation.setdefault("parameters", []).append(dict(IDEMPOTENCY_KEY))
                    responses.setdefault("400", dict(BAD_KEY))
            for status, response in responses.items():
                if status[:1] in ("4", "5"):
                    _as_problem(response)
    return schema


def _as_problem(response: dict[str, Any]) -> None:
    """The response's content becomes problem+json of the Problem schema, keeping its example."""
    media = response.get("content", {})
    example = next((m["example"] for m in media.values() if "example" in m), None)
    described: dict[str, Any] = {"schema": PROBLEM_REF}
    if example is not None:
        described["example"] = example
    response["content"] = {"application/problem+json": described}
    if response.get("description") == "Validation Error":  # FastAPI's default 422
        response["description"] = "Invalid input: the fields at fault are in `errors`"
