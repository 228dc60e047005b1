"""The Personalizer API's own OpenAPI document (/personalizer/openapi.json): valid, both shapes,
the key scheme, Personalizer's error body, camelCase fields, and examples that work as sent."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
import schemathesis
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from service.personalizer.openapi import REQUEST_EXAMPLES, ErrorResponse
from service.personalizer.preview import API_VERSION
from service.personalizer.schemas import RankResponseBody

DOCUMENT = "/personalizer/openapi.json"
KEY_HEADER = "Ocp-Apim-Subscription-Key"
PREVIEW = {"api-version": API_VERSION}
BOTH_SHAPES = {
    ("post", "rank"),
    ("post", "events/{eventId}/reward"),
    ("post", "events/{eventId}/activate"),
    ("get", "configurations/service"),
    ("put", "configurations/service"),
}


@pytest.fixture(scope="module")
def document(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    url = f"sqlite:///{tmp_path_factory.mktemp('pz-openapi') / 'pgs.db'}"
    with TestClient(create_app(Settings(database_url=url))) as client:
        answer = client.get(DOCUMENT)
    assert answer.status_code == 200
    document: dict[str, Any] = answer.json()
    return document


def _operations(document: dict[str, Any]) -> Iterator[tuple[str, str, dict[str, Any]]]:
    for path, operations in document["paths"].items():
        for method, operation in operations.items():
            yield path, method, operation


def test_the_document_is_valid_openapi(document: dict[str, Any]) -> None:
    schemathesis.openapi.from_dict(document).validate()  # the OpenAPI 3.1 meta-schema
    assert document["info"]["title"] == "Personalizer"
    ids = [op["operationId"] for _, _, op in _operations(document)]
    assert len(ids) == len(set(ids))
    for path, _, operation in _operations(document):  # every templated name is a declared parameter
        declared = {p["name"] for p in operation.get("parameters", []) if p["in"] == "path"}
        assert declared == {w.strip("{}") for w in path.split("/") if w.startswith("{")}, path


def test_it_serves_both_shapes_under_the_mount(document: dict[str, Any]) -> None:
    listed = {(method, path) for path, method, _ in _operations(document)}
    assert {(m, f"/v1.0/{p}") for m, p in BOTH_SHAPES} <= listed
    assert {(m, f"/{p}") for m, p in BOTH_SHAPES} <= listed
    assert {("get", "/configurations/policy"), ("put", "/configurations/policy")} <= listed
    assert document["servers"] == [{"url": "/personalizer"}]  # "Try it out" calls the mounted paths
    tags = {path: op["tags"] for path, _, op in _operations(document)}
    assert tags["/v1.0/rank"] == ["v1.0"] and tags["/rank"] == [API_VERSION]
    assert tags["/v1.1-preview.1/multislot/rank"] == ["v1.1-preview.1"] and tags["/multislot/rank"] == [
        API_VERSION
    ]
    multi_slot = document["paths"]["/multislot/rank"]["post"]["responses"]
    assert (
        multi_slot["400"]["content"]["application/json"]["example"]["error"]["code"] == "InvalidRankRequest"
    )
    assert set(multi_slot["201"]["content"]["application/json"]["example"]) == {"slots", "eventId"}


def test_the_key_is_a_security_scheme_sent_by_authorize(document: dict[str, Any]) -> None:
    assert document["components"]["securitySchemes"] == {
        "subscriptionKey": {
            "type": "apiKey",
            "in": "header",
            "name": KEY_HEADER,
            "description": document["components"]["securitySchemes"]["subscriptionKey"]["description"],
        }
    }
    for path, method, operation in _operations(document):
        assert operation["security"] == [{"subscriptionKey": []}], (method, path)
        assert KEY_HEADER not in {p["name"] for p in operation.get("parameters", [])}, (method, path)
        assert "401" in operation["responses"], (method, path)


def test_every_error_is_personalizers_error_body(document: dict[str, Any]) -> None:
    seen = 0
    for path, method, operation in _operations(document):
        assert "422" not in operation["responses"], (method, path)  # this API answers 400
        for status, response in operation["responses"].items():
            if status[0] in "45":
                media = response["content"]["application/json"]
                assert media["schema"] == {"$ref": "#/components/schemas/ErrorResponse"}, (method, path)
                ErrorResponse.model_validate(media["example"])
                seen += 1
    assert seen > 50
    schemas = document["components"]["schemas"]
    assert "HTTPValidationError" not in schemas and "ValidationError" not in schemas
    assert schemas["ErrorResponse"]["required"] == ["error"]
    assert {"code", "message", "target"} <= set(schemas["ErrorDetail"]["properties"])
    reward = document["paths"]["/v1.0/events/{eventId}/reward"]["post"]["responses"]
    assert reward["404"]["content"]["application/json"]["example"]["error"]["code"] == "ResourceNotFound"


def test_the_preview_documents_its_only_api_version(document: dict[str, Any]) -> None:
    for path, method, operation in _operations(document):
        versions = [p for p in operation.get("parameters", []) if p["name"] == "api-version"]
        if path.startswith(("/v1.0/", "/v1.1-preview.1/")):
            assert versions == [], (method, path)
            continue
        assert len(versions) == 1, (method, path)
        assert versions[0]["in"] == "query" and versions[0]["required"] is True
        assert versions[0]["schema"] == {"type": "string", "enum": [API_VERSION], "default": API_VERSION}
        assert operation["responses"]["404"]["content"]["application/json"]["example"]["error"]["code"] in (
            "404",
            "ResourceNotFound",
        )


def test_bodies_and_answers_have_personalizers_camel_case_names(document: dict[str, Any]) -> None:
    schemas = document["components"]["schemas"]
    assert set(schemas["RankRequestBody"]["properties"]) == {
        "contextFeatures", "actions", "excludedActions", "eventId", "deferActivation",
    }  # fmt: skip
    assert set(schemas["RankResponseBody"]["properties"]) == {"ranking", "eventId", "rewardActionId"}
    assert {"rewardWaitTime", "defaultReward", "explorationPercentage", "logRetentionDays"} <= set(
        schemas["ServiceConfiguration"]["properties"]
    )
    assert "modelRetrainDays" in schemas["PreviewServiceConfiguration"]["properties"]

    def answer(method: str, path: str) -> Any:
        return document["paths"][path][method]["responses"]["200"]["content"]["application/json"]["schema"]

    for method in ("get", "put"):
        assert answer(method, "/v1.0/configurations/service") == {
            "$ref": "#/components/schemas/ServiceConfiguration"
        }
        assert answer(method, "/configurations/service") == {
            "$ref": "#/components/schemas/PreviewServiceConfiguration"
        }
    assert answer("get", "/configurations/policy") == answer("put", "/configurations/policy")
    rank = document["paths"]["/v1.0/rank"]["post"]["responses"]["201"]
    assert rank["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/RankResponseBody"}
    assert rank["links"]["Reward"]["parameters"] == {"path.eventId": "$response.body#/eventId"}
    RankResponseBody.model_validate(rank["content"]["application/json"]["example"])


def test_the_examples_work_as_sent(database_url: str, make_key: Any) -> None:
    """What "Try it out" sends by default succeeds: rank twice (no eventId: no "already used"),
    reward the eventId it answered, put each configuration example."""
    key = make_key("docs")
    with TestClient(create_app(Settings(database_url=database_url, auth="required"))) as client:
        document = client.get(DOCUMENT).json()
        headers = {KEY_HEADER: key}
        for (method, path), example in REQUEST_EXAMPLES.items():
            body = document["paths"][path][method]["requestBody"]["content"]["application/json"]
            assert body["example"] == example
            params = {} if path.startswith(("/v1.0/", "/v1.1-preview.1/")) else PREVIEW
            if "{eventId}" in path:
                prefix = next((p for p in ("/v1.0", "/v1.1-preview.1") if path.startswith(f"{p}/")), "")
                rank = "/multislot/rank" if "/multislot/" in path else "/rank"
                ranked = client.post(f"/personalizer{prefix}{rank}", json=REQUEST_EXAMPLES[("post", rank)],
                                     params=params, headers=headers)  # fmt: skip
                path = path.replace("{eventId}", ranked.json()["eventId"])
            for _ in range(2):
                answer = client.request(
                    method, f"/personalizer{path}", json=example, params=params, headers=headers
                )
                assert answer.status_code in (200, 201, 204), (method, path, answer.text)


def test_real_error_bodies_match_the_documented_model(database_url: str, make_key: Any) -> None:
    key = make_key("docs errors")
    with TestClient(create_app(Settings(database_url=database_url, auth="required"))) as client:
        headers = {KEY_HEADER: key}
        answers = [
            client.post("/personalizer/v1.0/rank", json={"actions": []}),  # no key: 401
            client.post("/personalizer/v1.0/rank", json={"contextFeatures": []}, headers=headers),  # 400
            client.post("/personalizer/v1.0/events/nope/reward", json={"value": 1}, headers=headers),  # 404
            client.post("/personalizer/rank", json={"actions": []}, headers=headers),  # no api-version: 404
            client.post("/personalizer/multislot/rank", params=PREVIEW, headers=headers),  # 400
        ]
    assert [a.status_code for a in answers] == [401, 400, 404, 404, 400]
    for answer in answers:
        ErrorResponse.model_validate(answer.json())


def test_the_services_own_document_links_here_and_lists_no_personalizer_route(settings: Settings) -> None:
    schema = create_app(settings).openapi()
    assert "(/personalizer/docs)" in schema["info"]["description"]
    assert not [path for path in schema["paths"] if path.startswith("/personalizer")]
