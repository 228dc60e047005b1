"""The 2022-09-01-preview shape over plain HTTP: `/personalizer/{operation}?api-version=...`."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from service.app import create_app
from service.config import Settings
from service.personalizer.models import PersonalizerEvent
from service.personalizer.service import Personalizer
from tests.personalizer.conftest import BASE, actions, assert_error, event_count, rank_body

ROOT = "/personalizer"
Q = "?api-version=2022-09-01-preview"
ROUTES: list[tuple[str, str, dict[str, Any] | None]] = [
    ("POST", "/rank", rank_body()),
    ("POST", "/events/e/reward", {"value": 1.0}),
    ("POST", "/events/e/activate", None),
    ("GET", "/configurations/service", None),
    ("PUT", "/configurations/service", {}),
    ("GET", "/configurations/policy", None),
    ("PUT", "/configurations/policy", {"name": "p", "arguments": "--cb_explore_adf"}),
    ("DELETE", "/configurations/policy", None),
    ("POST", "/multislot/rank", {}),
    ("GET", "/model", None),
    ("PUT", "/model", {}),
    ("DELETE", "/model", None),
    ("GET", "/model/properties", None),
    ("GET", "/logs/properties", None),
    ("DELETE", "/logs", None),
    (
        "PUT",
        "/evaluations/e",
        {"name": "e", "startTime": "2026-01-01T00:00:00Z", "endTime": "2026-01-02T00:00:00Z"},
    ),
    ("GET", "/evaluations", None),
    ("GET", "/evaluations/e", None),
    ("DELETE", "/evaluations/e", None),
    ("POST", "/configurations/applyFromEvaluation", {"evaluationId": "e", "policyName": "p"}),
]
SERVICE_CONFIGURATION = {
    "rewardWaitTime": "PT10M",
    "defaultReward": 0.0,
    "rewardAggregation": "earliest",
    "explorationPercentage": 0.2,
    "modelExportFrequency": "PT5M",
    "modelRetrainDays": 0,
    "logRetentionDays": 90,
}


@pytest.mark.parametrize("version", [None, "", "v1.0", "2023-01-01"])
@pytest.mark.parametrize(("method", "path", "body"), ROUTES, ids=[f"{m} {p}" for m, p, _ in ROUTES])
def test_a_missing_or_unknown_api_version_is_the_gateways_404_and_changes_nothing(
    client: TestClient,
    loops: Personalizer,
    method: str,
    path: str,
    body: dict[str, Any] | None,
    version: str | None,
) -> None:
    before = client.get(f"{ROOT}/configurations/policy{Q}").json()
    query = "" if version is None else f"?api-version={version}"
    response = client.request(method, f"{ROOT}{path}{query}", json=body)
    assert_error(response, 404, "404", "Resource not found")
    assert "api-version=2022-09-01-preview" in response.json()["error"]["message"]
    assert event_count(loops) == 0
    assert client.get(f"{ROOT}/configurations/policy{Q}").json() == before


def test_the_api_version_is_checked_before_the_key(database_url: str) -> None:
    with TestClient(create_app(Settings(database_url=database_url, auth="required"))) as secured:
        assert_error(secured.post(f"{ROOT}/rank", json=rank_body()), 404, "404")
        assert_error(secured.post(f"{ROOT}/rank{Q}", json=rank_body()), 401, "401", "Access denied")
        wrong = {"Ocp-Apim-Subscription-Key": "nope"}
        assert_error(secured.get(f"{ROOT}/configurations/policy{Q}", headers=wrong), 401, "401")


def test_rank_reward_and_activate_have_the_references_shapes_and_codes(
    client: TestClient, loops: Personalizer
) -> None:
    response = client.post(f"{ROOT}/rank{Q}", json=rank_body(eventId="e1", excludedActions=["z"]))
    assert response.status_code == 201
    body = response.json()
    assert set(body) == {"ranking", "eventId", "rewardActionId"}
    assert body["eventId"] == "e1" and body["rewardActionId"] == body["ranking"][0]["id"] != "z"
    assert {r["id"]: r["probability"] for r in body["ranking"]}["z"] == 0.0
    reward = client.post(f"{ROOT}/events/e1/reward{Q}", json={"value": 1.0})
    assert (reward.status_code, reward.content) == (204, b"")
    client.post(f"{ROOT}/rank{Q}", json=rank_body(eventId="d", deferActivation=True))
    activated = client.post(f"{ROOT}/events/d/activate{Q}")
    assert (activated.status_code, activated.content) == (204, b"")
    with loops.sessions() as session:
        events = {e.event_id: e for e in session.scalars(select(PersonalizerEvent))}
    assert events["e1"].applied_reward == 1.0 and events["d"].activated_at is not None


def test_the_v1_and_preview_shapes_serve_one_loop(client: TestClient) -> None:
    client.post(f"{BASE}/rank", json=rank_body(eventId="v1"))
    assert_error(
        client.post(f"{ROOT}/rank{Q}", json=rank_body(eventId="v1")), 400, "BadRequest", "already used"
    )
    assert client.post(f"{ROOT}/events/v1/reward{Q}", json={"value": 1.0}).status_code == 204
    client.post(f"{ROOT}/rank{Q}", json=rank_body(eventId="preview"))
    assert client.post(f"{BASE}/events/preview/activate").status_code == 204


BAD_RANKS: list[tuple[str, dict[str, Any], str]] = [
    ("more than 50 actions", {"actions": actions(*[f"a{i}" for i in range(51)])}, "at most 50"),
    ("empty actions", {"actions": []}, "at least one action"),
    ("a number as features", {"actions": [{"id": "a", "features": [1]}]}, "valid dictionary"),
    ("too long an eventId", {"actions": actions("a"), "eventId": "e" * 257}, "256"),
]


@pytest.mark.parametrize(
    ("body", "words"), [(b, w) for _, b, w in BAD_RANKS], ids=[n for n, _, _ in BAD_RANKS]
)
def test_bad_ranks_are_400_bad_request_and_log_nothing(
    client: TestClient, loops: Personalizer, body: dict[str, Any], words: str
) -> None:
    assert_error(client.post(f"{ROOT}/rank{Q}", json=body), 400, "BadRequest", words)
    assert event_count(loops) == 0


def test_unknown_events_are_404_and_bad_rewards_400(client: TestClient) -> None:
    assert_error(
        client.post(f"{ROOT}/events/nope/reward{Q}", json={"value": 1}), 404, "ResourceNotFound", "nope"
    )
    assert_error(client.post(f"{ROOT}/events/nope/activate{Q}"), 404, "ResourceNotFound", "nope")
    client.post(f"{ROOT}/rank{Q}", json=rank_body(eventId="e"))
    assert_error(
        client.post(f"{ROOT}/events/e/reward{Q}", json={"value": "high"}), 400, "BadRequest", "value"
    )


def test_the_service_configuration_speaks_fractions_and_round_trips(client: TestClient) -> None:
    default = client.get(f"{ROOT}/configurations/service{Q}").json()
    assert (default["explorationPercentage"], default["rewardWaitTime"]) == (0.2, "PT10M")
    assert (default["modelRetrainDays"], default["isAutoOptimizationEnabled"]) == (0, False)
    assert client.get(f"{BASE}/configurations/service").json()["explorationPercentage"] == 20
    put = client.put(
        f"{ROOT}/configurations/service{Q}",
        json={**SERVICE_CONFIGURATION, "explorationPercentage": 0.07, "rewardAggregation": "sum"},
    )
    assert put.status_code == 200
    assert (put.json()["explorationPercentage"], put.json()["rewardAggregation"]) == (0.07, "sum")
    assert client.get(f"{ROOT}/configurations/service{Q}").json() == put.json()
    assert client.get(f"{BASE}/configurations/service").json()["explorationPercentage"] == 7.0
    # isAutoOptimizationEnabled: the challengers promote themselves (tests/personalizer/test_challengers.py)
    url = f"{ROOT}/configurations/service{Q}"
    on = client.put(url, json={**SERVICE_CONFIGURATION, "isAutoOptimizationEnabled": True}).json()
    assert on["isAutoOptimizationEnabled"] is True and client.get(url).json() == on
    unchanged = client.put(url, json=SERVICE_CONFIGURATION).json()  # absent: as it was
    assert unchanged["isAutoOptimizationEnabled"] is True
    off = client.put(url, json={**SERVICE_CONFIGURATION, "isAutoOptimizationEnabled": False}).json()
    assert off["isAutoOptimizationEnabled"] is False


BAD_CONFIGURATIONS: list[tuple[dict[str, Any], str, str]] = [
    ({"explorationPercentage": 20}, "BadRequest", "explorationPercentage"),
    ({"rewardWaitTime": "10 minutes"}, "BadRequest", "ISO 8601"),
    ({"modelRetrainDays": -1}, "BadRequest", "modelRetrainDays"),
    ({"isAutoOptimizationEnabled": "sometimes"}, "BadRequest", "isAutoOptimizationEnabled"),
    ({"logMirrorEnabled": True}, "InvalidServiceConfiguration", "logMirrorEnabled"),
]


@pytest.mark.parametrize(("change", "code", "words"), BAD_CONFIGURATIONS)
def test_bad_service_configurations_are_400_and_change_nothing(
    client: TestClient, change: dict[str, Any], code: str, words: str
) -> None:
    before = client.get(f"{ROOT}/configurations/service{Q}").json()
    response = client.put(f"{ROOT}/configurations/service{Q}", json={**SERVICE_CONFIGURATION, **change})
    assert_error(response, 400, code, words)
    assert client.get(f"{ROOT}/configurations/service{Q}").json() == before


def test_a_learning_mode_change_with_new_reward_settings_is_refused_as_personalizer_does(
    client: TestClient,
) -> None:
    url = f"{ROOT}/configurations/service{Q}"
    both = {**SERVICE_CONFIGURATION, "learningMode": "Apprentice", "defaultReward": 0.5}
    assert_error(client.put(url, json=both), 400, "InvalidLearningModeServiceConfiguration", "learning mode")
    assert client.get(url).json()["learningMode"] == "Online"
    mode = client.put(url, json={**SERVICE_CONFIGURATION, "learningMode": "Apprentice"})
    assert mode.status_code == 200 and mode.json()["learningMode"] == "Apprentice"
    rewards = client.put(url, json={**both, "rewardWaitTime": "PT1M"})  # the mode is unchanged now
    assert rewards.status_code == 200 and rewards.json()["rewardWaitTime"] == "PT1M"


def test_the_policy_sets_the_honoured_settings_keeps_the_others_and_resets(client: TestClient) -> None:
    default = client.get(f"{ROOT}/configurations/policy{Q}").json()
    assert default == {"name": "default", "arguments": "--cb_explore_adf --epsilon 0.2 -b 18 -q ::"}
    arguments = "--cb_explore_adf --epsilon 0.1 --dsjson --cb_type ips -l 0.25 --l1 1E-07 -b 12"
    put = client.put(f"{ROOT}/configurations/policy{Q}", json={"name": "mine", "arguments": arguments})
    assert put.status_code == 200
    assert put.json() == {
        "name": "mine",
        "arguments": "--cb_explore_adf --epsilon 0.1 -b 12 -l 0.25 --dsjson --cb_type ips --l1 1E-07",
    }
    config = client.get(f"{BASE}/configurations/service").json()
    assert (config["bits"], config["interactions"], config["explorationPercentage"]) == (12, [], 10.0)
    # VW's -l is the learner's rate (eta of its normalised adaptive step), as in VW; learningRate is
    # the article rule's alpha, which the -l of a VW command line never meant
    assert config["learner"]["learning_rate"] == 0.25 and config["learningRate"] == 0.5
    # A setting changed by the service configuration is what the policy then reports.
    client.put(
        f"{ROOT}/configurations/service{Q}", json={**SERVICE_CONFIGURATION, "explorationPercentage": 0.3}
    )
    again = client.get(f"{ROOT}/configurations/policy{Q}").json()
    assert (
        again["arguments"] == "--cb_explore_adf --epsilon 0.3 -b 12 -l 0.25 --dsjson --cb_type ips --l1 1E-07"
    )
    named = "--cb_explore_adf --experimental_full_name_interactions user|topic -b16"
    client.put(f"{ROOT}/configurations/policy{Q}", json={"name": "n", "arguments": named})
    assert client.get(f"{BASE}/configurations/service").json()["interactions"] == [["user", "topic"]]
    reset = client.delete(f"{ROOT}/configurations/policy{Q}")
    assert reset.status_code == 200
    assert reset.json() == {"name": "default", "arguments": "--cb_explore_adf --epsilon 0.3 -b 18 -q ::"}


BAD_POLICIES: list[tuple[dict[str, Any], str, str]] = [
    ({"name": "p", "arguments": "--epsilon 0.2"}, "InvalidPolicyConfiguration", "--cb_explore_adf"),
    ({"name": "p", "arguments": "--cb_explore_adf -q ua"}, "InvalidPolicyConfiguration", "first letters"),
    ({"name": "p", "arguments": "--cats 4 --bandwidth 1"}, "InvalidPolicyConfiguration", "--cats"),
    ({"name": "p", "arguments": "--cb_explore_adf -b 29"}, "InvalidPolicyConfiguration", "-b"),
    ({"name": "p", "arguments": "--cb_explore_adf --epsilon 1.5"}, "InvalidPolicyConfiguration", "--epsilon"),
    ({"name": "p", "arguments": "--cb_explore_adf --epsilon lots"}, "InvalidPolicyConfiguration", "number"),
    ({"name": "p", "arguments": "cb_explore_adf"}, "InvalidPolicyConfiguration", "not a Vowpal Wabbit"),
    ({"arguments": "--cb_explore_adf"}, "BadRequest", "name"),
    ({"name": " ", "arguments": "--cb_explore_adf"}, "BadRequest", "name"),
    ({"name": "p", "arguments": "--cb_explore_adf " + "-l 1 " * 300}, "BadRequest", "arguments"),
]


@pytest.mark.parametrize(("body", "code", "words"), BAD_POLICIES)
def test_bad_policies_are_400_and_change_nothing(
    client: TestClient, body: dict[str, Any], code: str, words: str
) -> None:
    before = client.get(f"{BASE}/configurations/service").json()
    assert_error(client.put(f"{ROOT}/configurations/policy{Q}", json=body), 400, code, words)
    assert client.get(f"{BASE}/configurations/service").json() == before


@pytest.mark.parametrize(
    "path", ["/multislot/rank", "/multislot/events/e/reward", "/multislot/events/e/activate"]
)
def test_multi_slot_is_served_in_this_shape_and_without_its_api_version_is_the_gateways_404(
    client: TestClient, loops: Personalizer, path: str
) -> None:
    """The multi-slot routes themselves: tests/personalizer/test_multislot_api.py."""
    body = {"actions": actions("x", "y"), "slots": [{"id": "s", "baselineAction": "nope"}]}
    assert_error(client.post(f"{ROOT}{path}", json=body), 404, "404", "api-version")
    code = "InvalidRankRequest" if path.endswith("rank") else "ResourceNotFound"
    status = 400 if path.endswith("rank") else 404
    assert_error(
        client.post(f"{ROOT}{path}{Q}", json={**body, "reward": [{"slotId": "s", "value": 1}]}), status, code
    )
    assert event_count(loops) == 0


def test_an_unserved_operation_of_the_preview_is_404(client: TestClient) -> None:
    assert_error(client.get(f"{ROOT}/featureImportances{Q}"), 404, "ResourceNotFound")
