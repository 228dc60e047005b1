"""The Personalizer API's own OpenAPI document (`/personalizer/openapi.json`, shown at /personalizer/docs).

Its own document, not a part of the service's `/openapi.json`: it is another API, with another key
header, another error body and another client (Azure's SDKs), and the service's schema is what its
generated clients are built from (service/api/openapi.py). What FastAPI writes is finished here:

* Operation ids are `<shape>-<method>-<path words>` (`v1-post-rank`,
  `preview-put-configurations-policy`): unique by construction, since a method and a path are, and
  readable; FastAPI's default repeats the path with underscores (`rank_v1_0_rank_post`). Each
  operation is tagged by its shape, `v1.0` or `2022-09-01-preview`, which the page shows as two
  sections.
* The key is the security scheme `subscriptionKey` (an API key in the `Ocp-Apim-Subscription-Key`
  header), so the page's Authorize button sends it; the header parameter that FastAPI documents
  from the dependency is dropped, as it would be a second box for the same header.
* Every error is Personalizer's `ErrorResponse` (`{"error": {"code", "message", "target"}}`),
  documented where it can happen: 400 where there is something to validate (FastAPI's 422, which
  this API never answers, is dropped with its components), 401, 404 for an unknown id and for the
  preview's missing api-version, 503 (with `Retry-After`), and 507 for writes.
* The preview's `api-version` is a required query parameter whose only value is
  `2022-09-01-preview` (its default): without it the route answers 404, so the page must send it.
* Bodies have examples that succeed when sent as they are (a rank without `eventId`, so that it
  can be sent again), and the routes answering a configuration as a plain dict document the model
  of the PUT on the same path, in camelCase as it is on the wire.
* Rank's answer links to reward and activate of its `eventId` (service.api.openapi.add_links).

The `servers` entry is FastAPI's: served under the mount, the document names `/personalizer` as its
server (the ASGI root_path), so "Try it out" calls /personalizer/v1.0/rank.
"""

from __future__ import annotations

import re
from functools import partial
from typing import Any

from fastapi import FastAPI
from fastapi.routing import APIRoute
from pydantic import BaseModel, ConfigDict, Field

from service.api.openapi import (
    INSUFFICIENT_STORAGE,
    RETRY_AFTER,
    WRITE_METHODS,
    Link,
    add_links,
    finish_openapi,
    use_error_schema,
)
from service.personalizer.deps import ACCESS_DENIED, KEY_HEADER
from service.personalizer.errors import BAD_REQUEST, INTERNAL, NOT_FOUND
from service.personalizer.multislot.requests import INVALID_RANK
from service.personalizer.multislot.routes import V1_1_PREVIEW_1
from service.personalizer.preview import API_VERSION

V1_PREFIX = "/v1.0/"
MULTI_SLOT_PREFIX = f"{V1_1_PREVIEW_1}/"
V1_TAG, MULTI_SLOT_TAG, PREVIEW_TAG = "v1.0", V1_1_PREVIEW_1.strip("/"), API_VERSION
SCHEME = "subscriptionKey"
ERROR_REF = {"$ref": "#/components/schemas/ErrorResponse"}
API_VERSION_PARAMETER = "api-version"

DESCRIPTION = """Azure AI Personalizer's REST API, served by this service under `/personalizer`:
an application written against Personalizer (or its SDKs) moves by changing its endpoint and key.
Two shapes, on the same loops: **v1.0** (`/personalizer/v1.0/rank`, ...) and
**2022-09-01-preview** (`/personalizer/rank?api-version=2022-09-01-preview`, ...; without that
api-version the preview routes answer 404); the multi-slot routes are also served under
**v1.1-preview.1**, the version that introduced them (`/personalizer/v1.1-preview.1/multislot/rank`).

**Key**: the `Ocp-Apim-Subscription-Key` header, one of this service's API keys
(`pgs keys create NAME`); *Authorize* sends it with every call. {key_note} Each key has its own
loop, shared by both shapes.

**Errors** are Personalizer's `{{"error": {{"code", "message", "target"}}}}` (`ErrorResponse`), not
the problem+json of the service's own API.

To try it: *rank* (its example ranks three articles for a reader), then *reward* the `eventId` it
answered. What each route does: docs/personalizer.md. The service's own API (policies, decisions,
jobs) is at [/docs](/docs)."""

TAGS = [
    {"name": V1_TAG, "description": "Personalizer v1.0, under `/personalizer/v1.0/`."},
    {
        "name": MULTI_SLOT_TAG,
        "description": "Multi-slot rank, reward and activate, under `/personalizer/v1.1-preview.1/` "
        "(the same routes are in the 2022-09-01-preview shape).",
    },
    {
        "name": PREVIEW_TAG,
        "description": f"The newer shape, under `/personalizer/`: every call takes "
        f"`?api-version={API_VERSION}`. `explorationPercentage` is a fraction (0.2) here.",
    },
]

RANK_EXAMPLE = {
    "contextFeatures": [{"reader": {"interest": "sports"}}, {"timeOfDay": "morning"}],
    "actions": [
        {"id": "news-article", "features": [{"topic": "politics", "words": 900}]},
        {"id": "sports-article", "features": [{"topic": "football", "words": 400}]},
        {"id": "weather-article", "features": [{"topic": "forecast", "words": 150}]},
    ],
    "excludedActions": [],
    "deferActivation": False,
}
REWARD_EXAMPLE = {"value": 1.0}
MULTI_SLOT_RANK_EXAMPLE = {
    "contextFeatures": [{"reader": {"interest": "sports"}}],
    "actions": RANK_EXAMPLE["actions"],
    "slots": [
        {
            "id": "hero",
            "features": [{"size": "large"}],
            "excludedActions": [],
            "baselineAction": "news-article",
        },
        {"id": "sidebar", "features": [{"size": "small"}], "baselineAction": "weather-article"},
    ],
    "deferActivation": False,
}
MULTI_SLOT_REWARD_EXAMPLE = {
    "reward": [{"slotId": "hero", "value": 1.0}, {"slotId": "sidebar", "value": 0.0}]
}
MULTI_SLOT_ANSWER_EXAMPLE = {
    "slots": [
        {"id": "hero", "rewardActionId": "sports-article"},
        {"id": "sidebar", "rewardActionId": "news-article"},
    ],
    "eventId": "4f95b797c11547068c7291642411e47a",
}
CONFIGURATION_EXAMPLE = {
    "rewardWaitTime": "PT10M",
    "defaultReward": 0.0,
    "rewardAggregation": "earliest",
    "explorationPercentage": 20,
    "logRetentionDays": 90,
    "learningMode": "Online",
}
PREVIEW_CONFIGURATION_EXAMPLE = {
    **CONFIGURATION_EXAMPLE,
    "explorationPercentage": 0.2,
    "modelRetrainDays": 0,
    "isAutoOptimizationEnabled": False,
    "logMirrorEnabled": False,
}
POLICY_EXAMPLE = {"name": "default", "arguments": "--cb_explore_adf --epsilon 0.2 -b 18 -q ::"}
REQUEST_EXAMPLES: dict[tuple[str, str], dict[str, Any]] = {
    ("post", "/v1.0/rank"): RANK_EXAMPLE,
    ("post", "/rank"): RANK_EXAMPLE,
    ("post", "/v1.0/events/{eventId}/reward"): REWARD_EXAMPLE,
    ("post", "/events/{eventId}/reward"): REWARD_EXAMPLE,
    ("put", "/v1.0/configurations/service"): CONFIGURATION_EXAMPLE,
    ("put", "/configurations/service"): PREVIEW_CONFIGURATION_EXAMPLE,
    ("put", "/configurations/policy"): POLICY_EXAMPLE,
    ("post", "/multislot/rank"): MULTI_SLOT_RANK_EXAMPLE,
    ("post", f"{V1_1_PREVIEW_1}/multislot/rank"): MULTI_SLOT_RANK_EXAMPLE,
    ("post", "/multislot/events/{eventId}/reward"): MULTI_SLOT_REWARD_EXAMPLE,
    ("post", f"{V1_1_PREVIEW_1}/multislot/events/{{eventId}}/reward"): MULTI_SLOT_REWARD_EXAMPLE,
}
RANK_ANSWER_EXAMPLE = {
    "ranking": [
        {"id": "sports-article", "probability": 0.8},
        {"id": "news-article", "probability": 0.1},
        {"id": "weather-article", "probability": 0.1},
    ],
    "eventId": "4f95b797c11547068c7291642411e47a",
    "rewardActionId": "sports-article",
}
MODEL_BODY = {
    "description": "A document of `GET model` (theta and the learner's settings), any content type",
    "required": True,
    "content": {"application/json": {"schema": {"type": "object", "additionalProperties": True}}},
}


class ErrorDetail(BaseModel):
    model_config = ConfigDict(extra="forbid")

    code: str = Field(
        description="`BadRequest`, `ResourceNotFound`, `InternalServerError`, or a route's own "
        "(`InvalidPolicyConfiguration`, ...); `401` and `404` are the gateway's, as Azure's"
    )
    message: str
    target: str | None = Field(None, description="The field at fault, when there is one")


class ErrorResponse(BaseModel):
    """Personalizer's error body (service/personalizer/errors.py renders it)."""

    model_config = ConfigDict(extra="forbid")

    error: ErrorDetail


def _error(code: str, message: str) -> dict[str, Any]:
    return {"error": {"code": code, "message": message}}


INVALID = _error(BAD_REQUEST, "The request is invalid: actions: Field required")
NOT_ELIGIBLE = _error(BAD_REQUEST, "Challenger '5a1e7c3d' is not eligible under lower_vs_upper: ...")
NOTHING_TO_ROLL_BACK = _error(BAD_REQUEST, "The loop has no promotion to roll back (GET history is empty).")
MULTI_SLOT_INVALID = _error(
    INVALID_RANK,
    "Invalid request: slots 'hero' and 'sidebar' have the same baselineAction 'news-article': "
    "each slot must have its own.",
)
UNKNOWN = {
    "eventId": _error(NOT_FOUND, "There is no rank event 'b5c4a6e2'."),
    "evaluationId": _error(NOT_FOUND, "There is no evaluation '0d6f8a52'."),
    "challengerId": _error(NOT_FOUND, "There is no challenger '5a1e7c3d'."),
}
NO_API_VERSION = _error(
    "404",
    f"Resource not found: this path is served with api-version={API_VERSION} (no api-version was "
    "sent); the v1.0 shape is under /personalizer/v1.0/.",
)
BUSY = _error(
    INTERNAL,
    "The database is busy (another process holds its write lock beyond the busy timeout, or it has "
    "no connection free); nothing was changed. Try again in 1 s.",
)
FULL = _error(
    INTERNAL,
    "The database is full (no space left on its disk, or at its size limit); nothing was changed. "
    "Reads still work; writes will succeed again once the operator makes room.",
)


def operation_id(route: APIRoute) -> str:
    """`<shape>-<method>-<path words>` (`v1-post-events-eventId-reward`), as the module says."""
    prefixes = {V1_PREFIX: "v1", MULTI_SLOT_PREFIX: MULTI_SLOT_TAG}
    prefix = next((p for p in prefixes if route.path.startswith(p)), "")
    shape = prefixes.get(prefix, "preview")
    words = [w.strip("{}") for w in route.path.removeprefix(prefix.rstrip("/")).split("/") if w]
    methods = "-".join(sorted(m.lower() for m in route.methods or ()))
    return "-".join([shape, methods, *words])


def describe_personalizer(app: FastAPI, *, auth_required: bool) -> None:
    """Make `app.openapi()` return the document described in this module (built once, then kept)."""
    finish_openapi(app, partial(finish, auth_required=auth_required))


def finish(schema: dict[str, Any], *, auth_required: bool) -> dict[str, Any]:
    key_note = (
        "It is required on this server."
        if auth_required
        else "This server does not check it (PGS_AUTH=disabled): there is one loop."
    )
    schema["info"]["description"] = DESCRIPTION.format(key_note=key_note)
    schema["tags"] = TAGS
    components = schema.setdefault("components", {})
    _rename_qualified_components(schema)
    use_error_schema(components, ErrorResponse)
    components["securitySchemes"] = {
        SCHEME: {
            "type": "apiKey",
            "in": "header",
            "name": KEY_HEADER,
            "description": f"An API key of this service (`pgs keys create NAME`). {key_note}",
        }
    }
    for path, operations in schema["paths"].items():
        for method, operation in operations.items():
            _finish_operation(path, method, operation, operations)
    add_links(schema, _rank_links(schema))
    return schema


def _finish_operation(path: str, method: str, operation: dict[str, Any], siblings: dict[str, Any]) -> None:
    preview = not path.startswith((V1_PREFIX, MULTI_SLOT_PREFIX))
    operation["tags"] = [
        PREVIEW_TAG if preview else MULTI_SLOT_TAG if path.startswith(MULTI_SLOT_PREFIX) else V1_TAG
    ]
    secured = _parameters(path, operation)
    if secured:
        operation["security"] = [{SCHEME: []}]
    if (method, path) == ("put", "/v1.0/model"):
        operation["requestBody"] = MODEL_BODY  # the route reads the raw body, whatever its type
    example = REQUEST_EXAMPLES.get((method, path))
    if example is not None:
        operation["requestBody"]["content"]["application/json"]["example"] = example
    if "/configurations/" in path:
        _document_answer_model(operation, siblings)
    if path in ("/v1.0/rank", "/rank"):
        operation["responses"]["201"]["content"]["application/json"]["example"] = RANK_ANSWER_EXAMPLE
    if path.endswith("/multislot/rank"):
        operation["responses"]["201"]["content"]["application/json"]["example"] = MULTI_SLOT_ANSWER_EXAMPLE
    _errors(path, method, operation, secured=secured, preview=preview)


def _parameters(path: str, operation: dict[str, Any]) -> bool:
    """The key header out (the security scheme sends it), api-version required with its one value,
    every name of the path declared; whether the operation checked the key."""
    parameters = operation.pop("parameters", [])
    secured = any(p["in"] == "header" and p["name"] == KEY_HEADER for p in parameters)
    parameters = [p for p in parameters if not (p["in"] == "header" and p["name"] == KEY_HEADER)]
    declared = {p["name"] for p in parameters if p["in"] == "path"}
    for name in re.findall(r"{(\w+)}", path):  # every name of the path, even one a route ignores
        if name not in declared:
            parameters.insert(0, {"name": name, "in": "path", "required": True, "schema": {"type": "string"}})
    for parameter in parameters:
        if parameter["in"] == "query" and parameter["name"] == API_VERSION_PARAMETER:
            parameter.update(
                required=True,
                schema={"type": "string", "enum": [API_VERSION], "default": API_VERSION},
                description=f"The API version: only `{API_VERSION}` is served (anything else: 404)",
            )
    if parameters:
        operation["parameters"] = parameters
    return secured


def _errors(path: str, method: str, operation: dict[str, Any], *, secured: bool, preview: bool) -> None:
    responses = operation["responses"]
    responses.pop("422", None)
    multi_slot = "/multislot/" in path
    validated = "requestBody" in operation or any(
        p["in"] == "query" and p["name"] != API_VERSION_PARAMETER for p in operation.get("parameters", [])
    )
    if multi_slot:
        responses["400"] = _answer(
            "The request breaks a rule of multi-slot (`InvalidRankRequest`, `InvalidRewardRequest`, "
            "`InvalidEventIdToActivate`, or `BadRequest` for a body that is not the reference's shape); "
            "the message says which rule",
            MULTI_SLOT_INVALID,
        )
    elif path.endswith("/promote"):
        responses["400"] = _answer(
            "The rule does not allow the promotion (send `force`), or it was promoted already (`BadRequest`)",
            NOT_ELIGIBLE,
        )
    elif path.endswith("/rollback"):
        responses["400"] = _answer(
            "There is nothing to roll back: the loop has no promotion (`BadRequest`)", NOTHING_TO_ROLL_BACK
        )
    elif validated:
        responses["400"] = _answer(
            "The request is invalid (`BadRequest`, or the route's own code); the message names the field",
            INVALID,
        )
    if secured:
        responses["401"] = _answer("No key, or one that is unknown or revoked", _error("401", ACCESS_DENIED))
    missing = []
    named = re.findall(r"{(\w+)}", path)
    if named:
        missing.append(f"No such {named[-1].removesuffix('Id')} in this loop (`ResourceNotFound`)")
    if preview:
        missing.append(f"api-version is missing or not `{API_VERSION}` (the gateway's `404`)")
    if missing:
        responses["404"] = _answer("; or ".join(missing), UNKNOWN[named[-1]] if named else NO_API_VERSION)
    busy = _answer("Try again after `Retry-After`: the database is busy", BUSY)
    responses["503"] = {**busy, "headers": {"Retry-After": RETRY_AFTER}}
    if method in WRITE_METHODS:
        responses["507"] = _answer(INSUFFICIENT_STORAGE["description"], FULL)


def _document_answer_model(operation: dict[str, Any], siblings: dict[str, Any]) -> None:
    """A configuration answered as a dict is documented as the model its PUT takes (the same fields)."""
    put_body = siblings.get("put", {}).get("requestBody", {}).get("content", {}).get("application/json")
    answer = operation["responses"].get("200", {}).get("content", {}).get("application/json")
    if put_body is not None and answer is not None and "$ref" not in answer.get("schema", {}):
        answer["schema"] = dict(put_body["schema"])


def _answer(description: str, example: dict[str, Any]) -> dict[str, Any]:
    media = {"schema": ERROR_REF, "example": example}
    return {"description": description, "content": {"application/json": media}}


def _rank_links(schema: dict[str, Any]) -> tuple[Link, ...]:
    """Rank's answer, to reward and activate of its eventId, in each shape that the document has."""
    ids = {op["operationId"] for ops in schema["paths"].values() for op in ops.values()}
    same_version = {f"query.{API_VERSION_PARAMETER}": f"$request.query.{API_VERSION_PARAMETER}"}
    links = []
    for shape, extra in (("v1", {}), ("preview", same_version)):
        source = f"{shape}-post-rank"
        for verb in ("Reward", "Activate"):
            target = f"{shape}-post-events-eventId-{verb.lower()}"
            if source in ids and target in ids:
                parameters = {"path.eventId": "$response.body#/eventId", **extra}
                links.append(Link(source, "201", verb, target, f"{verb} the ranked event", parameters))
    return tuple(links)


def _rename_qualified_components(schema: dict[str, Any]) -> None:
    """FastAPI names two models of one class name by their modules (`service__personalizer__preview__
    PolicyContract`); the page shows the class name, prefixed by its module's only when both remain."""
    schemas = schema.get("components", {}).get("schemas", {})
    qualified = [name for name in schemas if "__" in name]
    renames = {}
    for name in qualified:
        *modules, model = name.split("__")
        clash = sum(1 for other in qualified if other.rsplit("__", 1)[1] == model) > 1 or model in schemas
        prefix = "".join(part.title() for part in modules[-1].split("_")) if clash else ""
        renames[name] = prefix + model
    for old, new in renames.items():
        schemas[new] = schemas.pop(old)
    refs = {f"#/components/schemas/{old}": f"#/components/schemas/{new}" for old, new in renames.items()}
    _rewrite_refs(schema, refs)


def _rewrite_refs(node: Any, refs: dict[str, str]) -> None:
    if isinstance(node, dict):
        if isinstance(node.get("$ref"), str) and node["$ref"] in refs:
            node["$ref"] = refs[node["$ref"]]
        for value in node.values():
            _rewrite_refs(value, refs)
    elif isinstance(node, list):
        for value in node:
            _rewrite_refs(value, refs)
