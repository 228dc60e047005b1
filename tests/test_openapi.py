"""The OpenAPI schema generates good clients: stable operation ids, one Problem for every error."""

from __future__ import annotations

import copy
import itertools
import re
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.api.openapi import LINKS, Link, add_links
from service.app import create_app
from service.config import Settings
from service.schemas import Problem

JSON = {"content-type": "application/json"}


@pytest.fixture(scope="module")
def schema(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    url = f"sqlite:///{tmp_path_factory.mktemp('openapi') / 'pgs.db'}"
    return create_app(Settings(database_url=url)).openapi()


def _operations(schema: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [(path, method, op) for path, ops in schema["paths"].items() for method, op in ops.items()]


def test_operation_ids_are_tag_dash_function_and_unique(schema: dict[str, Any]) -> None:
    ids = [op["operationId"] for _, _, op in _operations(schema)]
    assert len(ids) == len(set(ids))
    assert all(re.fullmatch(r"[a-z]+-[a-z_]+", i) for i in ids), ids
    assert {"policies-create_decision", "policies-reward_decision", "jobs-create_job"} <= set(ids)


def test_every_error_response_is_problem_json_of_one_schema(schema: dict[str, Any]) -> None:
    seen = 0
    for path, method, op in _operations(schema):
        for status, response in op["responses"].items():
            if status[0] in "45":
                assert list(response["content"]) == ["application/problem+json"], (path, method, status)
                media = response["content"]["application/problem+json"]
                assert media["schema"] == {"$ref": "#/components/schemas/Problem"}, (path, method, status)
                seen += 1
    assert seen > 20
    assert "HTTPValidationError" not in schema["components"]["schemas"]
    problem = schema["components"]["schemas"]["Problem"]
    assert {"type", "title", "status", "detail"} <= set(problem["required"])
    assert "errors" in problem["properties"]


def test_real_error_bodies_are_problems(settings: Settings) -> None:
    """What the service answers validates against the Problem it documents."""
    with TestClient(create_app(settings)) as client:
        policy = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
        answers = [
            client.post(f"/v1/policies/{policy}/decisions", json={"state": [1, 2]}),  # domain 422, errors
            client.post(f"/v1/policies/{policy}/decisions", json={"state": "x"}),  # validation 422
            client.post(f"/v1/policies/{policy}/decisions", content=b"{", headers=JSON),  # 400
            client.get("/v1/policies/nope"),
            client.post("/v1/jobs", json={"environment": "puck_world", "epochs": 0}),
        ]
    for response in answers:
        assert response.status_code >= 400 and response.headers["content-type"] == "application/problem+json"
        Problem.model_validate(response.json())


def _resolve(schema: dict[str, Any], node: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in node:
        node = schema["components"]["schemas"][node["$ref"].rsplit("/", 1)[-1]]
    return node


def _has_pointer(schema: dict[str, Any], body: dict[str, Any], pointer: str) -> bool:
    """Whether a JSON pointer (`/id`) names a property of a response body schema."""
    node = _resolve(schema, body)
    for part in pointer.strip("/").split("/"):
        node = _resolve(schema, node.get("properties", {}).get(part, {}))
        if not node:
            return False
    return True


def _expressions(value: Any) -> list[str]:
    if isinstance(value, str):
        return [value] if value.startswith("$") else []
    if isinstance(value, dict):
        return [e for v in value.values() for e in _expressions(v)]
    if isinstance(value, list):
        return [e for v in value for e in _expressions(v)]
    return []


def test_every_link_leads_to_a_real_operation_and_reads_real_fields(schema: dict[str, Any]) -> None:
    """Each link names an operation that exists, parameters it has, a body it takes, and reads
    fields the source answer has (`$response.body#/x`) or parameters it was sent with."""
    by_id = {op["operationId"]: op for _, _, op in _operations(schema)}
    links = 0
    for _, _, op in _operations(schema):
        for response in op["responses"].values():
            for name, link in response.get("links", {}).items():
                links += 1
                target = by_id[link["operationId"]]
                params = {f"{p['in']}.{p['name']}" for p in target.get("parameters", [])}
                assert set(link.get("parameters", {})) <= params, (name, link)
                # every path parameter of the target is given
                assert {p for p in params if p.startswith("path.")} <= set(link.get("parameters", {})), name
                if "requestBody" in link:
                    assert "requestBody" in target, name
                for expression in _expressions(link):
                    if expression.startswith("$response.body#"):
                        body = response["content"]["application/json"]["schema"]
                        assert _has_pointer(schema, body, expression.removeprefix("$response.body#")), (
                            name,
                            expression,
                        )
                    else:
                        sent = {f"{p['in']}.{p['name']}" for p in op.get("parameters", [])}
                        assert expression.removeprefix("$request.") in sent, (name, expression)
    assert links == len(LINKS)


def test_links_chain_the_main_journeys(schema: dict[str, Any]) -> None:
    """policy -> decision -> reward (alone or in a batch) -> reward history; job -> events -> history."""
    follows = {
        (op["operationId"], link["operationId"])
        for _, _, op in _operations(schema)
        for response in op["responses"].values()
        for link in response.get("links", {}).values()
    }
    journeys = [
        [
            "policies-create_policy",
            "policies-create_decision",
            "policies-reward_decision",
            "policies-reward_history",
        ],
        [
            "policies-create_policy",
            "policies-create_decision",
            "policies-reward_batch",
            "policies-reward_history",
        ],
        ["jobs-create_job", "jobs-job_events", "jobs-job_history"],
    ]
    for journey in journeys:
        for step in itertools.pairwise(journey):
            assert step in follows, step


@pytest.mark.parametrize(
    ("link", "message"),
    [
        (Link("policies-create_policy", "201", "X", "policies-nope", "-"), "no operation policies-nope"),
        (Link("policies-create_policy", "200", "X", "policies-get_policy", "-"), "documents no 200"),
        (
            Link(
                "policies-create_policy",
                "201",
                "X",
                "policies-get_policy",
                "-",
                {"path.id": "$response.body#/id"},
            ),
            "has no parameter",
        ),
        (
            Link("jobs-create_job", "202", "X", "jobs-get_job", "-", {"path.job_id": "$request.path.job_id"}),
            "jobs-create_job has no parameter path.job_id",
        ),
        (
            Link("policies-create_policy", "201", "X", "policies-get_policy", "-", request_body={}),
            "takes no body",
        ),
    ],
)
def test_a_dangling_link_fails_the_schema_build(schema: dict[str, Any], link: Link, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        add_links(copy.deepcopy(schema), (link,))
