"""A bounded schemathesis run over the service's own OpenAPI schema: no 5xx, and every
response matches the schema it documents (status, content type, body)."""

from __future__ import annotations

import os

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import content_type_conformance, response_schema_conformance

from service.app import create_app
from service.config import Settings

pytestmark = pytest.mark.slow  # schemathesis over the whole API

MAX_EXAMPLES = int(os.environ.get("PGS_FUZZ_EXAMPLES", "30"))
CHECKS = [not_a_server_error, response_schema_conformance, content_type_conformance]


def test_no_server_errors_and_responses_match_the_schema(database_url: str) -> None:
    app = create_app(Settings(database_url=database_url))
    with TestClient(app) as client:  # runs the lifespan: the writer thread is up
        puck = client.post("/v1/policies", json={"template": "puck_world"}).json()
        client.post(f"/v1/policies/{puck['id']}/decisions", json={"state": [1, 2, 250, 250]})
        schema = schemathesis.openapi.from_asgi("/openapi.json", app)
        operations = [result.ok() for result in schema.get_all_operations()]
        assert len(operations) >= 10
        for operation in operations:

            @given(case=operation.as_strategy())
            @settings(
                max_examples=MAX_EXAMPLES,
                deadline=None,
                database=None,
                suppress_health_check=list(HealthCheck),
            )
            def call(case: schemathesis.Case) -> None:
                case.call_and_validate(checks=CHECKS)

            call()
