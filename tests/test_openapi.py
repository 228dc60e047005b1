"""The OpenAPI schema generates good clients: stable operation ids, one Problem for every error."""

from __future__ import annotations

import re
from typing import Any

import pytest
from fastapi.testclient import TestClient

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
