"""Every request a client can get wrong: a 4xx in Personalizer's error shape, and nothing changed."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from service.personalizer.models import PersonalizerEvent
from service.personalizer.service import Personalizer
from tests.personalizer.conftest import BASE, actions, assert_error, event_count, rank_body

BAD_RANKS: list[tuple[str, dict[str, Any], str]] = [
    ("more than 50 actions", {"actions": actions(*[f"a{i}" for i in range(51)])}, "at most 50"),
    ("empty actions", {"actions": []}, "at least one action"),
    ("no actions", {"contextFeatures": [{"a": 1}]}, "actions"),
    ("a number as features", {"actions": [{"id": "a", "features": [1]}]}, "valid dictionary"),
    ("a string as context", {"contextFeatures": "user", "actions": actions("a")}, "contextFeatures"),
    ("too long an eventId", {"actions": actions("a"), "eventId": "e" * 257}, "256"),
    ("an empty eventId", {"actions": actions("a"), "eventId": ""}, "256"),
    ("twice the same action id", {"actions": actions("a", "a")}, "unique"),
    ("an empty action id", {"actions": [{"id": "", "features": []}]}, "action id"),
    ("an unknown excluded id", {"actions": actions("a"), "excludedActions": ["b"]}, "not among"),
    (
        "every action excluded",
        {"actions": actions("a", "b"), "excludedActions": ["a", "b"]},
        "nothing to rank",
    ),
]


@pytest.mark.parametrize(
    ("body", "words"), [(b, w) for _, b, w in BAD_RANKS], ids=[n for n, _, _ in BAD_RANKS]
)
def test_bad_rank_requests_are_400_bad_request_and_log_no_event(
    client: TestClient, loops: Personalizer, body: dict[str, Any], words: str
) -> None:
    assert_error(client.post(f"{BASE}/rank", json=body), 400, "BadRequest", words)
    assert event_count(loops) == 0


def test_a_body_that_is_not_json_is_400(client: TestClient) -> None:
    response = client.post(f"{BASE}/rank", content=b"{not json", headers={"Content-Type": "application/json"})
    assert_error(response, 400, "BadRequest", "JSON")


def test_a_feature_that_is_not_a_finite_number_is_400(client: TestClient, loops: Personalizer) -> None:
    body = b'{"actions": [{"id": "a", "features": [{"k": 1e999}]}]}'
    response = client.post(f"{BASE}/rank", content=body, headers={"Content-Type": "application/json"})
    assert_error(response, 400, "BadRequest", "finite")
    assert event_count(loops) == 0


def test_unknown_event_ids_are_404_resource_not_found(client: TestClient) -> None:
    assert_error(
        client.post(f"{BASE}/events/nope/reward", json={"value": 1}), 404, "ResourceNotFound", "nope"
    )
    client.post(f"{BASE}/rank", json=rank_body(eventId="known"))
    assert_error(
        client.post(f"{BASE}/events/nope/reward", json={"value": 1}), 404, "ResourceNotFound", "nope"
    )
    assert_error(client.post(f"{BASE}/events/nope/activate"), 404, "ResourceNotFound", "nope")


def test_bad_rewards_are_400(client: TestClient, loops: Personalizer) -> None:
    client.post(f"{BASE}/rank", json=rank_body(eventId="e"))
    assert_error(client.post(f"{BASE}/events/e/reward", json={"value": "high"}), 400, "BadRequest", "value")
    assert_error(client.post(f"{BASE}/events/e/reward", json={}), 400, "BadRequest", "value")
    long_id = "e" * 257
    assert_error(client.post(f"{BASE}/events/{long_id}/reward", json={"value": 1}), 400, "BadRequest", "256")
    with loops.sessions() as session:
        assert session.scalars(select(PersonalizerEvent.reward_count)).one() == 0


BAD_CONFIGURATIONS: list[tuple[str, str]] = [
    ('"rewardWaitTime": "10 minutes"', "ISO 8601"),
    ('"rewardWaitTime": "PT0S"', "longer than zero"),
    ('"rewardAggregation": "average"', "rewardAggregation"),
    ('"explorationPercentage": 101', "explorationPercentage"),
    ('"learningMode": "Offline"', "learningMode"),
    ('"logRetentionDays": 0', "logRetentionDays"),
    ('"bits": 40', "bits"),
    ('"learningRate": -1', "learningRate"),
]


@pytest.mark.parametrize(("change", "words"), BAD_CONFIGURATIONS)
def test_bad_configurations_are_400_and_change_nothing(client: TestClient, change: str, words: str) -> None:
    before = client.get(f"{BASE}/configurations/service").json()
    body = (
        '{"rewardWaitTime": "PT10M", "defaultReward": 0, "rewardAggregation": "earliest", '
        '"explorationPercentage": 20, "logRetentionDays": 90, ' + change + "}"
    )
    response = client.put(
        f"{BASE}/configurations/service", content=body.encode(), headers={"Content-Type": "application/json"}
    )
    assert_error(response, 400, "BadRequest", words)
    assert client.get(f"{BASE}/configurations/service").json() == before


def test_an_unknown_path_is_404_in_personalizers_shape(client: TestClient) -> None:
    assert_error(client.get(f"{BASE}/nothing"), 404, "ResourceNotFound", "Not Found")
