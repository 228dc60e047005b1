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
* Every `/v1` POST documents the `Idempotency-Key` header (service.api.idempotency), and the
  400 of a malformed one.
* Every `/v1` operation documents 503 (try again after `Retry-After`: the writer is over
  PGS_MAX_PENDING_WRITES, or the database is busy), and every one that writes documents 507 (the
  database is full), so that generated clients know both.
* OpenAPI links (`LINKS`) say where an answer's ids lead: create a policy -> ask it for a
  decision -> reward that decision (alone or in a batch) -> read the reward history; create a job
  -> its events -> its history. Docs pages show them, and stateful fuzzers (schemathesis) follow
  them to chain calls on real ids (tests/test_openapi_stateful.py). They are declared once, in the
  table below, by operation id; building the schema fails if a link names an operation, a status
  or a parameter that does not exist, so a renamed route cannot leave a dangling link.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

from fastapi import FastAPI
from fastapi.routing import APIRoute
from pydantic import BaseModel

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


@dataclass(frozen=True)
class Link:
    """An OpenAPI link: the `status` answer of operation `source` gives `target` its parameters.

    `parameters` maps `<in>.<name>` of the target to a runtime expression on the source's exchange
    (`$response.body#/id`, `$request.path.job_id`); `request_body`, if any, is the target's body,
    runtime expressions allowed in its values."""

    source: str
    status: str
    name: str
    target: str
    description: str
    parameters: dict[str, str] = field(default_factory=dict)
    request_body: dict[str, Any] | None = None


POLICY_ID = "$response.body#/id"
LINKS: tuple[Link, ...] = (
    # A policy: ask it, read it, change it.
    Link("policies-create_policy", "201", "CreateDecision", "policies-create_decision",
         "Ask the new policy for a decision", {"path.policy_id": POLICY_ID}),
    Link("policies-create_policy", "201", "GetPolicy", "policies-get_policy",
         "Read the new policy", {"path.policy_id": POLICY_ID}),
    Link("policies-create_policy", "201", "PatchPolicy", "policies-patch_policy",
         "Change the new policy's options", {"path.policy_id": POLICY_ID}),
    Link("policies-create_policy", "201", "GetTheta", "policies-get_theta",
         "Export the new policy's theta", {"path.policy_id": POLICY_ID}),
    Link("policies-create_policy", "201", "RewardHistory", "policies-reward_history",
         "Read the new policy's reward history", {"path.policy_id": POLICY_ID}),
    Link("policies-create_policy", "201", "Rollout", "policies-policy_rollout",
         "Run the new policy once in Puck World", {"path.policy_id": POLICY_ID}),
    Link("policies-create_policy", "201", "DeletePolicy", "policies-delete_policy",
         "Delete the new policy", {"path.policy_id": POLICY_ID}),
    Link("policies-create_policy", "201", "TrainFromPolicy", "jobs-create_job",
         "Train a copy of the new policy", request_body={"from_policy": POLICY_ID}),
    Link("policies-get_theta", "200", "PutTheta", "policies-put_theta",
         "Import theta into the policy it was exported from",
         {"path.policy_id": "$response.body#/policy_id"}),
    # A decision: reward it (alone or in a batch), activate it, read what the rewards did.
    Link("policies-create_decision", "201", "RewardDecision", "policies-reward_decision",
         "Reward this decision", {"path.decision_id": "$response.body#/id"}),
    Link("policies-create_decision", "201", "RewardBatch", "policies-reward_batch",
         "Reward this decision in a batch", {"path.policy_id": "$response.body#/policy_id"},
         {"rewards": [{"decision_id": "$response.body#/id", "reward": 1.0}]}),
    Link("policies-create_decision", "201", "ActivateDecision", "policies-activate_decision",
         "Start this decision's reward window", {"path.decision_id": "$response.body#/id"}),
    Link("policies-create_decision", "201", "DecideAgain", "policies-create_decision",
         "Ask the same policy again", {"path.policy_id": "$response.body#/policy_id"}),
    Link("policies-reward_decision", "200", "RewardHistory", "policies-reward_history",
         "Read the reward history of the rewarded policy", {"path.policy_id": "$response.body#/policy_id"}),
    Link("policies-reward_decision", "200", "GetPolicy", "policies-get_policy",
         "Read the updated policy", {"path.policy_id": "$response.body#/policy_id"}),
    Link("policies-reward_decision", "200", "RewardAgain", "policies-reward_decision",
         "Reward it again (refused: 409)", {"path.decision_id": "$response.body#/decision_id"}),
    Link("policies-reward_batch", "200", "RewardHistory", "policies-reward_history",
         "Read the reward history of the rewarded policy", {"path.policy_id": "$response.body#/policy_id"}),
    Link("policies-activate_decision", "200", "RewardDecision", "policies-reward_decision",
         "Reward the activated decision", {"path.decision_id": "$response.body#/decision_id"}),
    # A job: follow it, stop it, read its history, use the policy it trains.
    Link("jobs-create_job", "202", "GetJob", "jobs-get_job",
         "Read the new job", {"path.job_id": "$response.body#/id"}),
    Link("jobs-create_job", "202", "JobEvents", "jobs-job_events",
         "Follow the new job's progress", {"path.job_id": "$response.body#/id"}),
    Link("jobs-create_job", "202", "JobHistory", "jobs-job_history",
         "Read the new job's history", {"path.job_id": "$response.body#/id"}),
    Link("jobs-create_job", "202", "CancelJob", "jobs-cancel_job",
         "Cancel the new job", {"path.job_id": "$response.body#/id"}),
    Link("jobs-create_job", "202", "DecideWithJobPolicy", "policies-create_decision",
         "Ask the policy this job trains for a decision", {"path.policy_id": "$response.body#/policy_id"}),
    Link("jobs-job_events", "200", "JobHistory", "jobs-job_history",
         "Read the history of the job whose events ended", {"path.job_id": "$request.path.job_id"}),
    Link("jobs-get_job", "200", "JobHistory", "jobs-job_history",
         "Read the job's history", {"path.job_id": "$response.body#/id"}),
    Link("jobs-cancel_job", "200", "JobHistory", "jobs-job_history",
         "Read the cancelled job's history", {"path.job_id": "$response.body#/id"}),
)  # fmt: skip


def operation_id(route: APIRoute) -> str:
    """`<first tag>-<endpoint name>`: unique because endpoint names are unique within a tag."""
    return f"{route.tags[0]}-{route.name}" if route.tags else route.name


def describe(app: FastAPI, *, auth_required: bool) -> None:
    """Make `app.openapi()` return the schema described in this module (built once, then kept)."""
    finish_openapi(app, partial(_finish, auth_required=auth_required))


def finish_openapi(app: FastAPI, finish: Callable[[dict[str, Any]], dict[str, Any]]) -> None:
    """Make `app.openapi()` return FastAPI's schema as `finish` completes it, built once, then kept
    (the service's document here, Personalizer's in service/personalizer/openapi.py)."""
    base_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = finish(base_openapi())
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def use_error_schema(components: dict[str, Any], model: type[BaseModel]) -> None:
    """The schema's one error body, `model`, among its `components` in place of FastAPI's
    validation error models (every error is answered in `model`'s shape)."""
    schemas = components.setdefault("schemas", {})
    for name in FASTAPI_VALIDATION_SCHEMAS:
        schemas.pop(name, None)
    error = model.model_json_schema(ref_template="#/components/schemas/{model}")
    schemas.update(error.pop("$defs", {}))
    schemas[model.__name__] = error


def _finish(schema: dict[str, Any], *, auth_required: bool) -> dict[str, Any]:
    components = schema.setdefault("components", {})
    use_error_schema(components, Problem)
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
    add_links(schema, LINKS)
    return schema


def add_links(schema: dict[str, Any], links: tuple[Link, ...]) -> None:
    """Write `links` into their source operations' responses, after checking that each names a real
    source answer, a real target operation and parameters the target has (ValueError if not)."""
    operations = {
        operation["operationId"]: operation
        for operations in schema["paths"].values()
        for operation in operations.values()
    }
    for link in links:
        source, target = operations.get(link.source), operations.get(link.target)
        if source is None or target is None:
            raise ValueError(
                f"link {link.name}: no operation {link.source if source is None else link.target}"
            )
        response = source["responses"].get(link.status)
        if response is None:
            raise ValueError(f"link {link.name}: {link.source} documents no {link.status} answer")
        unknown = set(link.parameters) - _parameters(target)
        if unknown:
            raise ValueError(f"link {link.name}: {link.target} has no parameter {sorted(unknown)}")
        for expression in link.parameters.values():
            if expression.startswith("$request.") and expression[9:] not in _parameters(source):
                raise ValueError(f"link {link.name}: {link.source} has no parameter {expression[9:]}")
        if link.request_body is not None and "requestBody" not in target:
            raise ValueError(f"link {link.name}: {link.target} takes no body")
        described: dict[str, Any] = {"operationId": link.target, "description": link.description}
        if link.parameters:
            described["parameters"] = dict(link.parameters)
        if link.request_body is not None:
            described["requestBody"] = link.request_body
        response.setdefault("links", {})[link.name] = described


def _parameters(operation: dict[str, Any]) -> set[str]:
    """An operation's parameters as `<in>.<name>` (`path.policy_id`), as links name them."""
    return {f"{p['in']}.{p['name']}" for p in operation.get("parameters", [])}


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
